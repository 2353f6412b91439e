"""Simulated OCT scanner (SPEC §4): ray casting against the scene's meshes, then A-scan
synthesis (``ascan.py``) into a log-compressed ``uint8`` C-scan.

One ray per A-scan at the voxel centres x = (i+0.5)·dx, y = (j+0.5)·dy, along +z of the
``oct`` frame (depth, pointing into the sample), from far above the volume so that a surface
above z = 0 still shadows what lies behind it. Only the nearest hit over all bodies returns
light; what falls outside the depth range [0, nz·dz) is lost.

Realism (``realism``): ``ideal`` is the model above, bit-identical for a seed; ``rig`` adds
a lateral PSF with a speckled surface tied to the material, a focus gate, specular saturation,
session brightness and noise-floor levels, vibration and drift (``realism.py``, wired by
``rig_scan.py``).

Time: rendering takes what it takes here, but each acquisition advances the rig clock
(``clock``, shared with the rig's hexapod) by what the real scanner would spend on the same
grid (``ScanTiming``).
"""

from __future__ import annotations

import datetime as dt
import itertools
import threading
import time
import weakref

import numpy as np
import numpy.typing as npt
import open3d as o3d

from server.devices.clock import SimulatedClock
from server.devices.interfaces import RigClock, Volume
from server.devices.lifecycle import Lifecycle, LifecycleDevice
from server.devices.presets import PRESETS, ScanPreset, lateral_pattern, window_of
from server.devices.sim.ascan import F32, AscanSynth, BufferPool, compress
from server.devices.sim.oct_model import (
    MATERIALS,
    TELESTO_II,
    Material,
    OctPhysics,
    RayHits,
    ScanTiming,
    SceneSource,
    SimBody,
)
from server.devices.sim.platform_model import REGION_DUST, REGION_TAPE, platform_mesh
from server.devices.sim.realism import (
    REALISMS,
    Realism,
    RigRealism,
    SessionLevels,
)
from server.devices.sim.rig_scan import RigScan
from server.geometry.transforms import FloatArray, apply_T, invert_T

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

#: Sub-grid (i, j slices), hit distance, triangle id and body-frame normal of one body's rays.
_BodyCast = tuple[
    tuple[slice, slice], npt.NDArray[np.float32], npt.NDArray[np.int64], F32, F32 | None
]
#: Largest linear volume ``acquire_linear`` builds (float32 voxels), to protect memory.
MAX_LINEAR_VOXELS = 1 << 26
#: What an acquisition of a closed simulated scanner raises (with DeviceError).
CLOSED = "simulated OCT is closed"
#: What 0 dB of a volume's ``db_window`` is: the model's intensities are in units of the noise
#: floor's mean, which sits at ``noise_floor_db`` (0, moved by a ``rig`` session's floor).
DB_REFERENCE = "the simulated scanner's nominal noise floor (its mean)"


class SimulatedOct(LifecycleDevice):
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
        seed: int | None = 0,
        timing: ScanTiming = TELESTO_II,
        clock: RigClock | None = None,
        realism: Realism = "ideal",
        rig_realism: RigRealism = RigRealism(),
        realtime: bool = False,
        optics_seed: int | None = None,
    ) -> None:
        if realism not in REALISMS:
            raise ValueError(f"unknown realism {realism!r}; choose one of {', '.join(REALISMS)}")
        self.realism: Realism = realism
        self.realtime = realtime
        """An acquisition takes its rig time in real time too (``time.sleep`` for the rest)."""
        self.timing = timing
        self.clock = SimulatedClock() if clock is None else clock
        """The rig clock: each acquisition advances it by ``acquisition_s``."""
        self._scene_source = scene
        self._preset = preset
        self._physics = physics
        self._rig_realism = rig_realism
        self.optics_entropy: int = np.random.SeedSequence(
            seed if optics_seed is None else optics_seed
        ).entropy
        """What the scanner's optics and the sample's surface fix across sessions (at ``rig``:
        the lateral PSF's sub-rays, the speckle's phases); ``optics_seed``, default ``seed``."""
        self._lock = threading.Lock()
        self._life = Lifecycle(device="the simulated OCT", not_ready=CLOSED, ready=True)
        self._scenes: weakref.WeakKeyDictionary[SimBody, tuple] = weakref.WeakKeyDictionary()
        nx, ny, nz = preset.shape
        dx, dy = (s / 1000.0 for s in preset.voxel_size_um[:2])
        # A-scan (i, j) is row i·ny + j of the volume seen as (nx·ny, nz): its C order.
        self._x_mm = (np.arange(nx) + 0.5) * dx
        self._y_mm = (np.arange(ny) + 0.5) * dy
        self._pitch_mm = np.array([dx, dy])
        self._window = np.zeros(2, dtype=int)
        """The first A-scan's (i, j) on the grid this one is a window of (a region's)."""
        self._pool = BufferPool((nx * ny, nz), np.uint8)
        self._start_session(seed)

    def _start_session(self, seed: int | None) -> None:
        """What one session draws from ``seed``: its noise, and at ``rig`` its levels, drift
        and vibration (the optics' draws come from ``optics_entropy``)."""
        self._seed = seed
        self._entropy = np.random.SeedSequence(seed).entropy
        self._count = 0
        self._last_hits: RayHits | None = None
        self._patterns: dict[str, SimulatedOct] = {}
        nx, ny, nz = self._preset.shape
        physics = self._physics
        table_rng = np.random.default_rng(np.random.SeedSequence(self._entropy, spawn_key=(0,)))
        # A table a quarter of the volume's size is plenty (each sample serves ≤ 4 A-scans,
        # at random other depths) and keeps small presets cheap to set up.
        n_table = min(physics.table_length, max(nx * ny * nz // 4, 1 << 18))
        self._rig: RigScan | None = None
        if self.realism == "rig":
            self._rig = RigScan(
                entropy=self._entropy,
                optics_entropy=self.optics_entropy,
                shape=(nx, ny),
                physics=physics,
                realism=self._rig_realism,
            )
            physics = self._rig.render_physics  # the session's noise floor
        self._display_physics = physics
        dz = self._preset.voxel_size_um[2] / 1000.0
        self._synth = AscanSynth(
            nz=nz, dz_mm=dz, physics=physics, rng=table_rng, table_length=n_table
        )

    def new_session(self, *, seed: int | None) -> None:
        """The scanner switched off and on again, as between a reference biopsy and its
        follow-up days or weeks later: the session drawn again from ``seed``. At ``rig``
        realism it has its own brightness and noise floor (each ±6 dB), noise, drift direction
        and vibration; the optics and the sample's speckle stay (``optics_entropy``)."""
        with self._lock:
            self._start_session(seed)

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
        """Vibration plus drift of the last acquisition, µm in the oct frame (``rig``)."""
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
        noise_at, speckle_at = self._synth.draw_offsets(rng, nx * ny)
        rows = self._pool.get()
        self._synth.background(rows, noise_at)
        self._render(rows, hits, noise_at, speckle_at, np.arange(nx * ny))
        extra = {} if self._rig is None else self._rig.metadata()
        physics = self._display_physics
        origin = (
            float(self._window[0] * self._pitch_mm[0]),
            float(self._window[1] * self._pitch_mm[1]),
        )
        return Volume(
            data=rows.reshape(nx, ny, nz),
            voxel_size_um=self._preset.voxel_size_um,
            acquired_at=dt.datetime.now(dt.UTC),
            origin_mm=(*origin, 0.0),
            metadata={
                "driver": self.name,
                "simulated": True,
                "preset": self._preset.name,
                "seed": self._seed,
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

    # --- PatternScanner ---------------------------------------------------------------------

    @property
    def patterns(self) -> tuple[ScanPreset, ...]:
        """Its own grid and the same field of view with 2x and 4x fewer A-scans per axis (the
        spectrometer's depth sampling stays: a real scanner's line rate does not depend on
        the lateral grid, so only the A-scan count sets the time)."""
        return (self._preset, *(lateral_pattern(self._preset, k) for k in (2, 4)))

    def acquire_pattern(self, pattern: ScanPreset) -> Volume:
        """One C-scan on a coarser grid, or on a window of its own (a ``RegionPattern`` from
        ``presets.grid_window``): the same scene, the same rig clock (advanced by that grid's
        acquisition time), the same session (noise floor, brightness, drift: the same seed),
        its own noise draws. A window's A-scans are the grid's own, with their own PSF (so a
        still sample shows the same speckle in both)."""
        if pattern == self._preset:
            return self.acquire()
        window = window_of(pattern, self._preset)
        if window is None and pattern not in self.patterns:
            names = ", ".join(p.name for p in self.patterns)
            raise ValueError(
                f"this scanner takes the patterns {names} or a window of {self._preset.name} "
                f"(presets.grid_window), not {pattern.name!r}"
            )
        key = pattern.name if window is None else f"window {pattern.shape[0]}x{pattern.shape[1]}"
        with self._lock:
            child = self._patterns.get(key)
            if child is None:
                grid = (
                    pattern
                    if window is None
                    else ScanPreset(key, pattern.shape, pattern.voxel_size_um)
                )
                child = SimulatedOct(
                    self._scene_source,
                    preset=grid,
                    physics=self._physics,
                    seed=self._entropy,  # the same session (its draws derive from it)
                    timing=self.timing,
                    clock=self.clock,
                    realism=self.realism,
                    rig_realism=self._rig_realism,
                    realtime=self.realtime,
                    optics_seed=self.optics_entropy,
                )
                self._patterns[key] = child
        with self._life.activity():
            if window is None:
                return child.acquire()
            return child._acquire_window(window, self._rig)

    def _acquire_window(self, window: tuple[int, int], parent: RigScan | None) -> Volume:
        """One C-scan of this grid placed at A-scan ``window`` of its parent's, whose sub-rays'
        PSF offsets (``parent``'s, the whole grid's) it takes."""
        nx, ny, _ = self._preset.shape
        (i0, j0), (dx, dy) = window, self._pitch_mm
        with self._lock, self._life.activity():
            self._window = np.array(window, dtype=int)
            self._x_mm = (np.arange(i0, i0 + nx) + 0.5) * dx
            self._y_mm = (np.arange(j0, j0 + ny) + 0.5) * dy
            if self._rig is not None and parent is not None:
                cut = parent.offsets_mm[:, i0 : i0 + nx, j0 : j0 + ny]
                self._rig.use_offsets(cut, reach_mm=parent.reach_mm)
            return self._acquire_locked()

    # --- for tests and benchmarks -----------------------------------------------------------

    @property
    def last_hits(self) -> RayHits | None:
        """The ray-casting result of the last acquisition (None before the first)."""
        return self._last_hits

    def acquire_linear(self, ascans: npt.ArrayLike | None = None) -> npt.NDArray[np.float32]:
        """One acquisition as LINEAR intensity (noise-floor units, before log compression).

        ``ascans``: optional (m, 2) integer (i, j) A-scan indices; returns (m, nz), else the
        whole (nx, ny, nz) volume (refused above ``MAX_LINEAR_VOXELS``). It counts as an
        acquisition: ``compress`` of it gives the bytes ``acquire`` would have given."""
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
            noise_at, speckle_at = self._synth.draw_offsets(rng, nx * ny)
            rows = np.empty((len(sel), nz), dtype=np.float32)
            self._synth.background(rows, noise_at[sel])
            self._render(rows, hits, noise_at[sel], speckle_at[sel], sel)
        return rows.reshape(nx, ny, nz) if ascans is None else rows

    def compress(self, intensity: npt.NDArray[np.floating]) -> npt.NDArray[np.uint8]:
        """The scanner's log compression of a linear intensity array."""
        return compress(np.ascontiguousarray(intensity, dtype=np.float32), self._display_physics)

    def cast(self, *, shift_mm: npt.ArrayLike | None = None, points: bool = False) -> RayHits:
        """Cast the rays against the scene as it is now (no volume, no counter step).

        ``shift_mm``: a rigid offset of the whole scene (vibration, drift); ``points``: also
        return each hit point in its body's frame and the surface normal in the oct frame
        (both for the ``rig`` realism)."""
        nx, ny, _ = self._preset.shape
        pts = np.zeros((nx, ny, 3), dtype=np.float32) if points else None
        n_oct = np.zeros((nx, ny, 3), dtype=np.float32) if points else None
        best_t = np.full((nx, ny), np.inf, dtype=np.float32)
        body_index = np.full((nx, ny), -1, dtype=np.int16)
        material_index = np.full((nx, ny), -1, dtype=np.int16)
        cos_inc = np.zeros((nx, ny), dtype=np.float32)
        names: list[str] = []
        materials: list[Material] = []
        for b, (body, T) in enumerate(self._scene_source.bodies_in_oct()):
            names.append(body.name)
            T_oct_body = np.asarray(T, dtype=np.float64)
            if shift_mm is not None:
                T_oct_body = T_oct_body.copy()
                T_oct_body[:3, 3] += np.asarray(shift_mm, dtype=np.float64)
            cast = self._cast_body(body, T_oct_body, points=pts is not None)
            if cast is None:
                continue
            sub, t, prim, n_body, p_body = cast
            nearer = t < best_t[sub]
            best_t[sub][nearer] = t[nearer]
            body_index[sub][nearer] = b
            if pts is not None and n_oct is not None and p_body is not None:
                pts[sub][nearer] = p_body[nearer]
                n_oct[sub][nearer] = n_body[nearer] @ T_oct_body[:3, :3].T.astype(np.float32)
            # The ray is +z in oct: |cos θ| = |z of the normal in oct| = |(R n)_z|.
            R_z = T_oct_body[2, :3].astype(np.float32)
            cos_inc[sub][nearer] = np.abs(n_body[nearer] @ R_z)
            region = 0 if body.triangle_region is None else body.triangle_region[prim[nearer]]
            own = (body.material, *body.region_materials)
            materials += [m for m in dict.fromkeys(own) if m not in materials]
            lut = np.array([materials.index(m) for m in own], dtype=np.int16)
            material_index[sub][nearer] = lut[region]
        depth = np.where(np.isfinite(best_t), self._physics.ray_start_z_mm + best_t, np.nan)
        return RayHits(
            depth_mm=depth,
            body_index=body_index,
            body_names=tuple(names),
            cos_incidence=cos_inc,
            material_index=material_index,
            materials=tuple(materials),
            points_body_mm=pts,
            normals_oct=n_oct,
        )

    # --- internals --------------------------------------------------------------------------

    def _begin(self) -> tuple[RayHits, np.random.Generator, int]:
        """One acquisition's rays and noise draws; lock held, inside an activity."""
        # The whole raster is scanned (a subset of acquire_linear's A-scans included).
        rig_time_s = self.clock.now_s()
        self.clock.advance(self.acquisition_s)
        index = self._count
        if self._rig is None:
            hits = self.cast()
        else:
            hits = self._rig.cast(self, rig_time_s=rig_time_s, index=index)
        self._last_hits = hits
        self._count += 1
        seq = np.random.SeedSequence(self._entropy, spawn_key=(1, index))
        return hits, np.random.default_rng(seq), index

    def _render(
        self,
        rows: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
        hits: RayHits,
        noise_at: npt.NDArray[np.int64],
        speckle_at: npt.NDArray[np.int64],
        sel: npt.NDArray[np.int64],
    ) -> None:
        """Signal windows of the selected A-scans ``sel`` (row r of ``rows`` is A-scan
        ``sel[r]``), one material at a time."""
        mat = hits.material_index.reshape(-1)[sel]
        depth = hits.depth_mm.reshape(-1)[sel]
        cos_inc = hits.cos_incidence.reshape(-1)[sel].astype(np.float64)
        gain_scale, surface_scale = (None, None) if self._rig is None else self._rig.scales(sel)
        for m, material in enumerate(hits.materials):
            r = np.nonzero(mat == m)[0]
            self._synth.render(
                rows,
                row_index=r,
                z_hit_mm=depth[r],
                cos_incidence=cos_inc[r],
                material=material,
                noise_offsets=noise_at,
                speckle_offsets=speckle_at,
                gain_scale=gain_scale,
                surface_scale=surface_scale,
            )
        if self._rig is not None:
            self._rig.saturate(rows, hits, sel=sel, noise_at=noise_at, synth=self._synth)

    @property
    def scene_source(self) -> SceneSource:
        return self._scene_source

    @property
    def grid_mm(self) -> tuple[FloatArray, FloatArray]:
        """The A-scans' x and y (voxel centres), mm."""
        return self._x_mm, self._y_mm

    def raycasting_scene(
        self, body: SimBody
    ) -> tuple[o3d.t.geometry.RaycastingScene, npt.NDArray[np.float64]]:
        """The body's scene (built once per body) and its bounding box corners (8, 3)."""
        cached = self._scenes.get(body)
        if cached is None:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(body.mesh))
            box = body.mesh.get_axis_aligned_bounding_box()
            corners = np.asarray(box.get_box_points(), dtype=np.float64)
            cached = self._scenes[body] = (scene, corners)
        return cached

    def _cast_body(
        self,
        body: SimBody,
        T_oct_body: FloatArray,
        *,
        points: bool = False,
    ) -> _BodyCast | None:
        """Hit distance (inf: none), triangle id, body-frame normal (and hit point, with
        ``points``) for the rays of the sub-grid under the body's bounding box (None when that
        is empty)."""
        scene, corners = self.raycasting_scene(body)
        xy = apply_T(T_oct_body, corners)[:, :2]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        nx, ny, _ = self._preset.shape
        g = self._window  # this grid's first A-scan on the whole field's
        i0, j0 = np.maximum(np.floor(lo / self._pitch_mm - 0.5).astype(int) - g, 0)
        i1, j1 = np.minimum(np.ceil(hi / self._pitch_mm - 0.5).astype(int) + 1 - g, (nx, ny))
        if i0 >= i1 or j0 >= j1:
            return None
        T_body_oct = invert_T(T_oct_body)
        R = T_body_oct[:3, :3]
        t0 = T_body_oct[:3, 3] + self._physics.ray_start_z_mm * R[:, 2]
        # Origins (x_i, y_j, z_start) in the body frame: x_i R e_x + (y_j R e_y + t0).
        rays = np.empty((i1 - i0, j1 - j0, 6), dtype=np.float32)
        rays[..., :3] = (self._x_mm[i0:i1, None, None] * R[:, 0]) + (
            self._y_mm[j0:j1, None] * R[:, 1] + t0
        )
        rays[..., 3:] = R[:, 2]  # the oct +z direction, in the body frame
        t = np.empty(rays.shape[:2], dtype=np.float32)
        prim = np.empty(rays.shape[:2], dtype=np.int64)
        normals = np.empty((*rays.shape[:2], 3), dtype=np.float32)
        edges = np.linspace(0, len(rays), max(1, self._physics.cast_chunks) + 1).astype(int)
        for a, b in itertools.pairwise(edges):
            out = scene.cast_rays(o3d.core.Tensor.from_numpy(rays[a:b]))
            t[a:b] = out["t_hit"].numpy()
            prim[a:b] = out["primitive_ids"].numpy()
            normals[a:b] = out["primitive_normals"].numpy()
        prim[~np.isfinite(t)] = 0  # INVALID_ID; these rays are never looked up
        p_body = None
        if points:
            p_body = rays[..., :3] + np.where(np.isfinite(t), t, 0.0)[..., None] * rays[..., 3:]
        return (slice(i0, i1), slice(j0, j1)), t, prim, normals, p_body


def make_platform_body(*, seed: int = 0) -> SimBody:
    """The hexapod's moving platform top as seen from above: an anodised plate whose top is
    the plane z = 0 of its frame (+z up), with M3 tapped holes, dust, fibres and a strip of
    tape (``platform_model.platform_mesh``). Deterministic from the seed."""
    mesh, region = platform_mesh(seed=seed)
    extra = {REGION_DUST: MATERIALS["dust"], REGION_TAPE: MATERIALS["tape"]}
    return SimBody(
        name="platform",
        mesh=mesh,
        material=MATERIALS["platform"],
        region_materials=tuple(extra[r] for r in sorted(extra)),
        triangle_region=region,
    )
