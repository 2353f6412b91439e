"""Simulated OCT scanner (SPEC §4): ray casting against the scene's meshes (``raycast.py``),
then A-scan synthesis (``ascan.py``, with a session's draws: ``oct_session.py``) into a
log-compressed ``uint8`` C-scan.

One ray per A-scan at the voxel centres x = (i+0.5)·dx, y = (j+0.5)·dy, along +z of the
``oct`` frame (depth, pointing into the sample), from far above the volume so that a surface
above z = 0 still shadows what lies behind it. Only the nearest hit over all bodies returns
light; what falls outside the depth range [0, nz·dz) is lost.

Realism (``realism``): ``ideal`` is the model above, bit-identical for a seed; ``rig`` adds
a lateral PSF with a speckled surface tied to the material, bulk speckle and texture fixed to
the material (``bulk.py``), a focus gate, specular saturation, session brightness and
noise-floor levels, motion within each C-scan on the rig clock (``motion.py``) (``realism.py``,
wired by ``rig_scan.py``), the DC residue, fixed-pattern lines, glints and ghosts, and the
artefacts a session is given (``set_artefacts``: fixed lines, a cover, the mirror, the
motion; ``artefacts.py``).

Time: rendering takes what it takes here, but each acquisition advances the rig clock
(``clock``, shared with the rig's hexapod) by what the real scanner would spend on the same
grid (``ScanTiming``).
"""

from __future__ import annotations

import datetime as dt
import threading
import time

import numpy as np
import numpy.typing as npt

from server.devices.clock import SimulatedClock
from server.devices.interfaces import AcquisitionKind, RigClock, Volume
from server.devices.lifecycle import Lifecycle, LifecycleDevice
from server.devices.presets import PRESETS, ScanPreset
from server.devices.sim.artefacts import NO_ARTEFACTS, Artefacts
from server.devices.sim.ascan import BufferPool, compress
from server.devices.sim.motion import ScanMotion
from server.devices.sim.oct_model import (
    MATERIALS,
    TELESTO_II,
    Material,
    OctPhysics,
    RayHits,
    ScanTiming,
    SceneSource,
    Seed,
    SimBody,
)
from server.devices.sim.oct_patterns import PatternScanning
from server.devices.sim.oct_session import OctSession, seed_entropy
from server.devices.sim.platform_model import make_platform_body
from server.devices.sim.raycast import CastingScene, RayGrid
from server.devices.sim.realism import (
    REALISMS,
    Realism,
    RigRealism,
    SessionLevels,
)
from server.geometry.transforms import FloatArray

__all__ = [  # the scanner's data types live in oct_model; they are this module's interface too
    "MATERIALS",
    "TELESTO_II",
    "Material",
    "OctPhysics",
    "RayHits",
    "ScanTiming",
    "SceneSource",
    "SimBody",
    "SimulatedOct",
    "make_platform_body",
]

#: Largest linear volume ``acquire_linear`` builds (float32 voxels), to protect memory.
MAX_LINEAR_VOXELS = 1 << 26
#: What an acquisition of a closed simulated scanner raises (with DeviceError).
CLOSED = "simulated OCT is closed"
#: What 0 dB of a volume's ``db_window`` is: the model's intensities are in units of the noise
#: floor's mean, which sits at ``noise_floor_db`` (0, moved by a ``rig`` session's floor).
DB_REFERENCE = "the simulated scanner's nominal noise floor (its mean)"


class SimulatedOct(PatternScanning, LifecycleDevice):
    """``OctScanner`` adapter that renders C-scans of a ``SceneSource``.

    Same seed and same scene give identical bytes; each successive acquisition draws new
    noise (generators derive from the seed and an acquisition counter); ``seed=None`` draws
    fresh entropy; ``optics_seed`` (default ``seed``) seeds what stays from one session to
    the next (``optics_entropy``). Each acquisition advances the rig clock ``clock`` (its own
    unless one is given) by ``timing.acquisition_s`` of the preset's grid; with ``realtime``
    it also takes that long in real time (it returns when a real scanner would have: the
    rendering's own time counts towards it), as a paced rig for demos and the API benchmark.
    Its ``state``: ``ready`` from the start, ``active`` while it acquires, ``disconnected``
    once closed."""

    name: str = "simulated"
    simulated: bool = True
    takes_regions: bool = True
    """``acquire_pattern`` takes a ``RegionPattern`` that is a window of its grid
    (``presets.grid_window``)."""

    def __init__(
        self,
        scene: SceneSource,
        *,
        preset: ScanPreset = PRESETS["full"],
        physics: OctPhysics = OctPhysics(),
        seed: Seed | None = 0,
        timing: ScanTiming = TELESTO_II,
        clock: RigClock | None = None,
        realism: Realism = "ideal",
        rig_realism: RigRealism = RigRealism(),
        realtime: bool = False,
        optics_seed: Seed | None = None,
        pattern_kind: AcquisitionKind = "full",
    ) -> None:
        if realism not in REALISMS:
            raise ValueError(f"unknown realism {realism!r}; choose one of {', '.join(REALISMS)}")
        self.realism: Realism = realism
        self.realtime = realtime
        """An acquisition takes its rig time in real time too (``time.sleep`` for the rest)."""
        self.timing = timing
        self.clock = SimulatedClock() if clock is None else clock
        """The rig clock: each acquisition advances it by ``acquisition_s``."""
        self.pattern_kind: AcquisitionKind = pattern_kind
        """What its grid is to the scanner that made it (``acquire_pattern``'s children: a
        window or a coarser grid), booked with each acquisition's time."""
        self._scene_source = scene
        self._preset = preset
        self._physics = physics
        self._rig_realism = rig_realism
        self.optics_entropy: Seed = seed_entropy(seed if optics_seed is None else optics_seed)
        """What the scanner's optics and the sample's surface fix across sessions (at ``rig``:
        the lateral PSF's sub-rays, the speckle's phases); ``optics_seed``, default ``seed``."""
        self._lock = threading.Lock()
        self._life = Lifecycle(device="the simulated OCT", not_ready=CLOSED, ready=True)
        self._grid = RayGrid(scene, preset=preset, physics=physics)
        """The A-scans' rays and their casts (a window's: placed on its parent's grid)."""
        nx, ny, nz = preset.shape
        self._pool = BufferPool((nx * ny, nz), np.uint8)
        self._motion: ScanMotion = rig_realism.motion
        """The motion within its C-scans at ``rig`` (``set_motion``), kept across sessions."""
        self._artefacts: Artefacts = NO_ARTEFACTS
        self._start_session(seed)

    def _start_session(self, seed: Seed | None) -> None:
        """What one session draws from ``seed``: its noise, and at ``rig`` its levels, drift
        and vibration (the optics' draws come from ``optics_entropy``)."""
        self._session = OctSession(
            seed=seed,
            preset=self._preset,
            physics=self._physics,
            realism=self.realism,
            rig_realism=self._rig_realism,
            optics_entropy=self.optics_entropy,
        )
        self._rig = self._session.rig
        """The session's ``rig`` realism (None at ``ideal``)."""
        if self._rig is not None:
            self._rig.set_motion(self._motion)
        self._last_hits: RayHits | None = None
        self._patterns: dict[str, PatternScanning] = {}
        if self._rig is not None:
            self._rig.set_artefacts(self._artefacts)

    def new_session(self, *, seed: int | None) -> None:
        """The scanner switched off and on again, as between a reference biopsy and its
        follow-up days or weeks later: the session drawn again from ``seed``. At ``rig``
        realism it has its own brightness and noise floor (each ±6 dB), noise, drift direction
        and vibration; the optics and the sample's speckle stay (``optics_entropy``)."""
        with self._lock:
            self._start_session(seed)

    @property
    def motion(self) -> ScanMotion:
        """The motion within its C-scans at ``rig`` (``set_motion``)."""
        return self._motion

    def set_motion(self, motion: ScanMotion) -> None:
        """The motion within C-scans (``sim.motion``) from the next one on, in this and later
        sessions, on its patterns and windows too; no effect at ``ideal``."""
        with self._lock:
            self._motion = motion
            if self._rig is not None:
                self._rig.set_motion(motion)
            children = list(self._patterns.values())
        for child in children:
            child.set_motion(motion)

    @property
    def artefacts(self) -> Artefacts:
        """The situational artefacts its volumes show (``set_artefacts``; none by default)."""
        return self._artefacts

    def set_artefacts(self, artefacts: Artefacts) -> None:
        """Show ``artefacts`` (fixed lines, a cover, the mirror; the motion's keys over the
        rig's default motion, ``set_motion``) from
        the next acquisition on, in this session and the next ones, on every pattern. Only
        at ``rig`` realism: ValueError at ``ideal`` unless they are none."""
        if self._rig is None and not artefacts.empty:
            raise ValueError("artefacts need realism 'rig' (the ideal scanner has none)")
        with self._lock:
            self._artefacts = artefacts
            if self._rig is not None:
                self._rig.set_artefacts(artefacts)
            children = list(self._patterns.values())
        for child in children:
            child.set_artefacts(artefacts)
        # The motion key acts on the motion within C-scans (``ScanMotion``, the rig's defaults
        # under the keys given).
        given = (
            None if artefacts.motion is None else artefacts.motion.model_dump(exclude_unset=True)
        )
        self.set_motion(self._rig_realism.motion.with_overrides(given))

    # --- OctScanner -------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int, int]:
        return self._preset.shape

    @property
    def voxel_size_um(self) -> tuple[float, float, float]:
        return self._preset.voxel_size_um

    @property
    def preset(self) -> ScanPreset:
        return self._preset

    @property
    def physics(self) -> OctPhysics:
        return self._physics

    @property
    def session(self) -> SessionLevels | None:
        """This session's brightness and noise floor (``rig`` realism; None at ``ideal``)."""
        return None if self._rig is None else self._rig.session

    def drift_mm(self) -> FloatArray:
        """The rig's thermal drift now (oct frame, mm; zero at ``ideal``): the scene as the
        scanner sees it is shifted by it, so the true pose includes it."""
        return np.zeros(3) if self._rig is None else self._rig.drift_mm(self.clock.now_s())

    @property
    def last_offset_um(self) -> FloatArray | None:
        """The mean offset (vibration, settling, drift) of the scene over the last
        acquisition, µm in the oct frame (``rig``)."""
        return None if self._rig is None else self._rig.last_offset_mm * 1000.0

    @property
    def acquisition_s(self) -> float:
        """Rig time of one acquisition of the preset's grid."""
        return self.timing.acquisition_s(self._preset.shape)

    def close(self) -> None:
        self._life.unlinked(forget=True)

    def acquire(self) -> Volume:
        """Render one C-scan of the scene as it is now (blocking)."""
        with self._lock, self._life.activity():
            return self._acquire_locked()

    def _acquire_locked(self) -> Volume:
        start_s = time.monotonic()
        volume = self._render_volume()
        if self.realtime:  # a real scanner's volume is ready after its acquisition time
            time.sleep(max(0.0, self.acquisition_s - (time.monotonic() - start_s)))
        return volume

    def _render_volume(self) -> Volume:
        hits, rng, index = self._begin()
        nx, ny, nz = self._preset.shape
        noise_at, speckle_at = self._session.synth.draw_offsets(rng, nx * ny)
        rows = self._pool.get()
        self._session.synth.background(rows, noise_at)
        self._session.render(rows, hits, noise_at, speckle_at, np.arange(nx * ny))
        extra = {} if self._rig is None else self._rig.metadata()
        physics = self._session.display_physics
        origin = self._grid.origin_mm
        return Volume(
            data=rows.reshape(nx, ny, nz),
            voxel_size_um=self._preset.voxel_size_um,
            acquired_at=dt.datetime.now(dt.UTC),
            origin_mm=(*origin, 0.0),
            metadata={
                "driver": self.name,
                "simulated": True,
                "preset": self._preset.name,
                "seed": self._session.seed,
                "acquisition": index,
                "acquisition_s": self.acquisition_s,
                "bodies": list(hits.body_names),
                "realism": self.realism,
                # Counts are dB on this window (count 0 → lo, 255 → hi): the viewer's dB scale.
                "db_window": [physics.display_min_db, physics.display_max_db],
                "db_reference": DB_REFERENCE,
                "noise_floor_db": physics.noise_floor_db,
                "origin_mm": [*origin, 0.0],
                **extra,
            },
        )

    # --- PatternScanner (``oct_patterns``) ----------------------------------------------------

    def _new_child(self, grid: ScanPreset, *, kind: AcquisitionKind) -> PatternScanning:
        """A scanner of ``grid`` in this one's session, with its motion and artefacts."""
        child = SimulatedOct(
            self._scene_source,
            preset=grid,
            physics=self._physics,
            seed=self._session.entropy,  # the same session (its draws derive from it)
            timing=self.timing,
            clock=self.clock,
            realism=self.realism,
            rig_realism=self._rig_realism,
            realtime=self.realtime,
            optics_seed=self.optics_entropy,
            pattern_kind=kind,
        )
        child.set_motion(self._motion)
        child.set_artefacts(self._artefacts)
        return child

    # --- for tests and benchmarks -----------------------------------------------------------

    @property
    def last_hits(self) -> RayHits | None:
        """The ray-casting result of the last acquisition (None before the first)."""
        return self._last_hits

    def acquire_linear(self, ascans: npt.ArrayLike | None = None) -> npt.NDArray[np.float32]:
        """One acquisition as LINEAR intensity (noise-floor units, before log compression).

        ``ascans``: optional (m, 2) integer (i, j) A-scan indices; returns (m, nz), else the
        whole (nx, ny, nz) volume (refused above ``MAX_LINEAR_VOXELS``). It counts as an
        acquisition: ``compress`` of it gives the bytes ``acquire`` would have given, but at
        ``rig`` where artefacts lie on top of the rendered bytes (the fixed pattern, a
        cover's faces, the mirror: ``acquire`` adds them to each byte's bin centre, so some
        1 % of the voxels differ, by a few counts where the floor clips at byte 0)."""
        nx, ny, nz = self._preset.shape
        if ascans is None:
            sel = np.arange(nx * ny)
        else:
            ij = np.asarray(ascans, dtype=np.int64).reshape(-1, 2)
            if np.any((ij < 0) | (ij >= (nx, ny))):
                raise ValueError("A-scan index outside the grid")
            sel = ij[:, 0] * ny + ij[:, 1]
        if len(sel) * nz > MAX_LINEAR_VOXELS:
            raise ValueError(f"{len(sel)} A-scans x {nz} voxels is too large a linear volume")
        with self._lock, self._life.activity():
            hits, rng, _ = self._begin()
            noise_at, speckle_at = self._session.synth.draw_offsets(rng, nx * ny)
            rows = np.empty((len(sel), nz), dtype=np.float32)
            self._session.synth.background(rows, noise_at[sel])
            self._session.render(rows, hits, noise_at[sel], speckle_at[sel], sel)
        return rows.reshape(nx, ny, nz) if ascans is None else rows

    def compress(self, intensity: npt.NDArray[np.floating]) -> npt.NDArray[np.uint8]:
        """The scanner's log compression of a linear intensity array."""
        return compress(
            np.ascontiguousarray(intensity, dtype=np.float32), self._session.display_physics
        )

    def cast(self, *, shift_mm: npt.ArrayLike | None = None, points: bool = False) -> RayHits:
        """Cast the rays against the scene as it is now (no volume, no counter step):
        ``RayGrid.cast``."""
        return self._grid.cast(shift_mm=shift_mm, points=points)

    # --- internals --------------------------------------------------------------------------

    def _begin(self) -> tuple[RayHits, np.random.Generator, int]:
        """One acquisition's rays and noise draws; lock held, inside an activity."""
        # The whole raster is scanned (a subset of acquire_linear's A-scans included).
        rig_time_s = self.clock.now_s()
        self.clock.advance(self.acquisition_s, cause="acquisition", pattern=self.pattern_kind)
        index = self._session.count
        if self._rig is None:
            hits = self.cast()
        else:
            hits = self._rig.cast(self, rig_time_s=rig_time_s, index=index)
        self._last_hits = hits
        self._session.count += 1
        return hits, self._session.acquisition_rng(index), index

    @property
    def scene_source(self) -> SceneSource:
        return self._scene_source

    @property
    def grid_mm(self) -> tuple[FloatArray, FloatArray]:
        """The A-scans' x and y (voxel centres), mm."""
        return self._grid.x_mm, self._grid.y_mm

    def raycasting_scene(self, body: SimBody) -> CastingScene:
        """The body's scene (built once per body) and its bounding box corners (8, 3)."""
        return self._grid.raycasting_scene(body)
