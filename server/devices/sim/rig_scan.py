"""The ``rig`` realism wired into one simulated scanner (``SimulatedOct``): its session
levels, beam (sub-ray offsets) and drift direction, drawn once from the scanner's seed, and
per acquisition the shifted, sub-ray cast, the render factors and the saturation.

The effects themselves are ``realism.py``'s functions. Random streams use spawn keys of
their own (3, …) so that the ``ideal`` streams (0 and 1, …) are untouched."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

from server.devices.sim import artefact_covers as covers
from server.devices.sim.artefact_scan import ArtefactScan, RenderContext
from server.devices.sim.artefacts import Artefacts
from server.devices.sim.ascan import AscanSynth, compress
from server.devices.sim.bulk import BulkParams, BulkRows, bulk_field, surface_speckle
from server.devices.sim.motion import (
    MotionDraws,
    MotionSource,
    ScanMotion,
    ascan_times_s,
    creep_mm,
    scan_offsets_mm,
)
from server.devices.sim.oct_model import (
    OctPhysics,
    RayHits,
    Seed,
)
from server.devices.sim.realism import (
    CombinedHits,
    RigRealism,
    combine_subrays,
    draw_session,
    focus_gate_db,
    psf_offsets,
    saturate,
    saturated_mask,
)
from server.devices.sim.subray_cast import (
    SUBRAY_FIELDS,
    CastingScanner,
    cast_points,
    discontinuities,
    shifted,
    tangent_subrays,
)


class RigScan:
    """The ``rig`` realism state of one scanner (one session)."""

    def __init__(
        self,
        *,
        entropy: Seed,
        optics_entropy: Seed,
        shape: tuple[int, int],
        physics: OctPhysics,
        realism: RigRealism,
    ) -> None:
        self.realism = realism
        self._entropy = entropy
        # The optics' and the surface's draws (PSF sub-rays, speckle phases) stay across
        # sessions: the same material under the same optics gives the same speckle.
        self._optics_entropy = optics_entropy
        self.session = draw_session(self._rng(0), realism)
        self.render_physics = dataclasses.replace(
            physics, noise_floor_db=physics.noise_floor_db + self.session.noise_floor_db
        )
        """The physics rendered with: the session's noise floor on the display scale."""
        self.offsets_mm = psf_offsets(self._rng(1, entropy=self._optics_entropy), shape, realism)
        d = self._rng(2).normal(size=3)
        self.drift_direction = d / np.linalg.norm(d)
        self.motion: ScanMotion = realism.motion
        """The motion within its C-scans (``set_motion`` overrides it for a trial)."""
        self.draws = MotionDraws.draw(self._rng(5), self.drift_direction)
        self.key = int(self._rng(3, entropy=self._optics_entropy).integers(1 << 62))
        self.reach_mm = float(np.abs(self.offsets_mm).max()) if self.offsets_mm.size else 0.0
        self.last_edge_fraction = 0.0
        """Share of the last acquisition's A-scans whose sub-rays were cast for real."""
        self.last_offset_mm = np.zeros(3)
        """The last acquisition's mean offset of the scene (oct frame, mm)."""
        self.last_offsets_mm = np.zeros((0, 0, 3))
        """(nx, ny, 3) its offset at each A-scan's time."""
        self.last_combined: CombinedHits | None = None
        self._bulk_seed = int(self._rng(6, entropy=self._optics_entropy).integers(1 << 62))
        self._bulk_input: dict[str, npt.NDArray[Any]] = {}
        self._bulk: BulkRows | None = None
        self._gain = np.zeros(0)
        self._surface = np.zeros(0)
        self._streak: dict[type, npt.NDArray[Any]] = {}
        self.extra = ArtefactScan(rng_for=self._rng, realism=realism)
        """The session's artefacts: its default residue and the situational ones given."""

    @property
    def artefacts(self) -> Artefacts:
        """The situational artefacts of the session (``motion`` included, passed through)."""
        return self.extra.artefacts

    def set_artefacts(self, artefacts: Artefacts) -> None:
        """Take ``artefacts`` for the next acquisitions."""
        self.extra.set(artefacts)

    def use_offsets(self, offsets_mm: npt.NDArray[np.float32], *, reach_mm: float) -> None:
        """Take these sub-ray offsets (sub_rays, nx, ny, 2) and the PSF's reach for the next
        acquisitions: a window's, cut from the whole grid's (its A-scans are the grid's)."""
        if offsets_mm.shape != self.offsets_mm.shape:
            raise ValueError(f"offsets of shape {self.offsets_mm.shape}, got {offsets_mm.shape}")
        self.offsets_mm = np.ascontiguousarray(offsets_mm)
        self.reach_mm = reach_mm

    def set_motion(self, motion: ScanMotion) -> None:
        """Take this motion from the next acquisition on (a trial's ``artefacts.motion``)."""
        self.motion = motion

    def drift_mm(self, rig_time_s: float) -> npt.NDArray[np.float64]:
        """The drift (creep) at ``rig_time_s`` (oct frame, mm): part of the true pose."""
        return creep_mm(rig_time_s, motion=self.motion, draws=self.draws)

    def scan_offsets_mm(
        self, scanner: CastingScanner, *, rig_time_s: float
    ) -> npt.NDArray[np.float64]:
        """(nx, ny, 3) the scene's offset at each A-scan's time of a C-scan starting at
        ``rig_time_s``: vibration, the hexapod's ringing after its last move, creep."""
        x_mm, y_mm = scanner.grid_mm
        t = scanner.timing
        times = ascan_times_s(
            (len(x_mm), len(y_mm)),
            start_s=rig_time_s,
            line_rate_hz=t.line_rate_hz,
            flyback_s=t.flyback_s,
        )
        source = scanner.scene_source
        move = source.last_move_oct() if isinstance(source, MotionSource) else None
        return scan_offsets_mm(times, motion=self.motion, draws=self.draws, move=move)

    def _rng(self, *key: int, entropy: Seed | None = None) -> np.random.Generator:
        seq = np.random.SeedSequence(
            self._entropy if entropy is None else entropy, spawn_key=(3, *key)
        )
        return np.random.default_rng(seq)

    def cast(self, scanner: CastingScanner, *, rig_time_s: float, index: int) -> RayHits:
        """One acquisition's cast: the scene shifted at each A-scan by the motion at its time
        (``scan_offsets_mm``); each A-scan's sub-rays on its centre hit's tangent plane, or
        cast for real where a discontinuity (an edge, a hole, a miss) lies within the PSF's
        reach; combined into each A-scan's surface (``combine_subrays``)."""
        offsets = self.scan_offsets_mm(scanner, rig_time_s=rig_time_s)
        shift = offsets.reshape(-1, 3).mean(axis=0)
        self.last_offset_mm, self.last_offsets_mm = shift, offsets
        bodies = [(b, shifted(T, shift)) for b, T in scanner.scene_source.bodies_in_oct()]
        centre = scanner.cast(shift_mm=offsets, points=True)
        assert centre.points_body_mm is not None and centre.normals_oct is not None
        materials = list(centre.materials)
        x_mm, y_mm = scanner.grid_mm
        pitch = (
            float(x_mm[1] - x_mm[0]) if len(x_mm) > 1 else 1.0,
            float(y_mm[1] - y_mm[0]) if len(y_mm) > 1 else 1.0,
        )
        edge = discontinuities(centre, pitch_mm=pitch, reach_mm=self.reach_mm, realism=self.realism)
        ij = np.argwhere(edge)
        R_body_oct = np.stack([T[:3, :3].T for _, T in bodies]).astype(np.float32)
        casts = []
        residual = (offsets - shift)[ij[:, 0], ij[:, 1]]  # each edge A-scan's own motion
        for psf in self.offsets_mm:
            sub = tangent_subrays(centre, psf, R_body_oct)
            if len(ij):
                xy = np.stack([x_mm[ij[:, 0]], y_mm[ij[:, 1]]], axis=1) + psf[ij[:, 0], ij[:, 1]]
                got = cast_points(scanner, bodies, xy, materials, shift_mm=residual)
                for field, value in zip(SUBRAY_FIELDS, got, strict=True):
                    getattr(sub, field)[ij[:, 0], ij[:, 1]] = value
            casts.append(sub)
        c = combine_subrays(casts, realism=self.realism)
        # The cover's refraction moves what lies under it deeper (artefact_covers).
        source = scanner.scene_source
        level = source.R_oct_level() if isinstance(source, covers.LevelSource) else None
        c, cover_db = self.extra.through_cover(
            c,
            bodies=bodies,
            grid_mm=scanner.grid_mm,
            index=index,
            R_oct_level=level,
            offsets_mm=offsets - shift,  # the cover rides on the platform as the sample does
        )
        self.last_combined = c
        self.last_edge_fraction = float(edge.mean())
        camera_db = focus_gate_db(np.nan_to_num(c.depth_mm, nan=0.0), self.realism)
        camera_db += self.session.brightness_db + cover_db
        level_db = camera_db - self.session.noise_floor_db
        self._gain = (c.fraction * 10.0 ** (level_db / 10.0)).reshape(-1)
        speckle = surface_speckle(
            c.points_body_mm,
            c.body_index,
            R_body_oct,
            lateral_fwhm_um=self.realism.lateral_fwhm_um,
            key=self.key,
        ).reshape(c.depth_mm.shape)
        glint = self.extra.glints(c, materials=materials, camera_db=camera_db, speckle=speckle)
        self._surface = (speckle * glint).reshape(-1)
        self._bulk_input = {
            "points_body_mm": centre.points_body_mm,
            "surface_depth_mm": c.depth_mm,
            "body_index": c.body_index,
            "R_body_oct": R_body_oct,
        }
        self._bulk = None
        return RayHits(
            depth_mm=c.depth_mm,
            body_index=c.body_index,
            body_names=centre.body_names,
            cos_incidence=c.cos_incidence,
            material_index=c.material_index,
            materials=tuple(materials),
        )

    def scales(self, sel: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.float64], ...]:
        """Per row of the rendered A-scans ``sel``: the signal gain (PSF coverage, focus gate,
        session brightness) and the surface's speckle."""
        return self._gain[sel], self._surface[sel]

    def bulk(self, sel: npt.NDArray[np.int64], synth: AscanSynth) -> BulkRows:
        """The bulk speckle and texture, fixed to the material, of the rendered A-scans
        ``sel`` of the last cast (``bulk.py``; tables per depth grid, from the optics)."""
        if self._bulk is None:
            r = self.realism
            params = BulkParams(
                lateral_fwhm_um=r.lateral_fwhm_um,
                axial_fwhm_um=synth.physics.axial_resolution_um,
                texture_db=r.texture_db,
                texture_cell_um=r.texture_cell_um,
                texture_axial_um=r.texture_axial_um,
            )
            field = bulk_field(params, dz_mm=synth.dz_mm, nz=synth.nz, seed=self._bulk_seed)
            self._bulk = field.rows(**self._bulk_input)
        return self._bulk.select(sel)

    def saturate(
        self,
        rows: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
        hits: RayHits,
        *,
        sel: npt.NDArray[np.int64],
        noise_at: npt.NDArray[np.int64],
        synth: AscanSynth,
    ) -> None:
        """Saturate the rendered A-scans whose smooth surface faces the beam: a streak over
        the whole A-scan (the row's own noise, ``streak_db`` up) and a clipped surface."""
        if self.last_combined is None:
            return
        nz, dz = synth.nz, synth.dz_mm
        names = tuple(m.name for m in hits.materials)
        mask = saturated_mask(
            self.last_combined, names, nz=nz, dz_mm=dz, realism=self.realism
        ).reshape(-1)[sel]
        depth = hits.depth_mm.reshape(-1)[sel]
        with np.errstate(invalid="ignore"):
            inside = (depth >= 0.0) & (depth < nz * dz)
        mask |= self.extra.glint_saturated(sel) & inside  # glints that clip the camera
        r = np.nonzero(mask)[0]
        self.extra.saturated = (r, depth[r])
        if len(r) == 0:
            return
        k = np.floor(depth[r] / dz).astype(np.int64)
        self.lay_streaks(rows, r, k, noise_at[r], synth)

    def lay_streaks(
        self,
        rows: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
        r: npt.NDArray[np.int64],
        k: npt.NDArray[np.int64],
        noise_at: npt.NDArray[np.int64],
        synth: AscanSynth,
    ) -> None:
        """Saturate rows ``r`` at voxels ``k``: a streak over the whole A-scan (the row's own
        noise at ``noise_at``, ``streak_db`` up) and the voxels about ``k`` clipped (none
        where ``k`` is -1)."""
        nz = synth.nz
        if rows.dtype == np.uint8:
            table = self._streak.get(np.uint8)
            if table is None:
                level = np.float32(10.0 ** (self.realism.streak_db / 10.0))
                table = compress(synth.noise_linear * level, self.render_physics)
                self._streak[np.uint8] = table
            top = 255.0
        else:
            table = synth.noise_linear * np.float32(10.0 ** (self.realism.streak_db / 10.0))
            ph = self.render_physics
            top = 10.0 ** ((ph.display_max_db - ph.noise_floor_db) / 10.0)
        windows = np.lib.stride_tricks.sliding_window_view(table, nz)
        shown = k >= 0  # a return above zero delay (not shown) streaks without a clip
        saturate(
            rows,
            row_index=r[shown],
            surface_voxel=k[shown],
            streak=windows[noise_at[shown]],
            top=top,
        )
        if not shown.all():
            hidden = r[~shown]
            rows[hidden] = np.maximum(rows[hidden], windows[noise_at[~shown]])

    def finish(
        self,
        rows: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
        hits: RayHits,
        *,
        sel: npt.NDArray[np.int64],
        noise_at: npt.NDArray[np.int64],
        speckle_at: npt.NDArray[np.int64],
        synth: AscanSynth,
    ) -> None:
        """The artefacts on top of the rendered A-scans ``sel`` (``ArtefactScan``)."""

        def streak(rows: Any, r: Any, k: Any, at: Any) -> None:
            self.lay_streaks(rows, r, k, at, synth)

        ctx = RenderContext(
            sel=sel,
            synth=synth,
            physics=self.render_physics,
            session=self.session,
            gain=self._gain[sel],
            surface=self._surface[sel],
            noise_at=noise_at,
            speckle_at=speckle_at,
            streak=streak,
        )
        self.extra.after_render(rows, hits, ctx)

    def metadata(self) -> dict[str, Any]:
        """What a volume records of the rig: session levels and this acquisition's offset."""
        return {
            "session_brightness_db": round(self.session.brightness_db, 3),
            "session_noise_floor_db": round(self.session.noise_floor_db, 3),
            "rigid_offset_um": [round(float(v) * 1000.0, 4) for v in self.last_offset_mm],
            "motion_rms_um": [round(float(v) * 1000.0, 4) for v in self._motion_rms_mm()],
            "motion": dataclasses.asdict(self.motion),
            "lateral_fwhm_um": self.realism.lateral_fwhm_um,
            "sub_rays": len(self.offsets_mm),
        }

    def _motion_rms_mm(self) -> npt.NDArray[np.float64]:
        """Rms per axis of the last C-scan's offsets about their mean (in-scan motion)."""
        d = self.last_offsets_mm.reshape(-1, 3) - self.last_offset_mm
        return np.sqrt(np.mean(d * d, axis=0)) if len(d) else np.zeros(3)
