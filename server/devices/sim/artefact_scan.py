"""The artefacts of one ``rig`` session wired into its scanner (``RigScan`` holds one
``ArtefactScan``): the session's defaults (DC residue, fixed-pattern lines, glints,
harmonic ghosts: ``RigRealism``) and the situational artefacts it was given
(``Artefacts``: fixed lines, a cover, the mirror; ``motion`` is held here for motion within
a C-scan to act on).

Per acquisition: ``through_cover`` moves the cast's hits by the cover's refraction and
``glints`` brightens moist surfaces (before rendering); ``after_render`` adds what lies on
top of the rendered A-scans: the cover's faces, the mirror image, the harmonic ghosts, the
fixed pattern last (it adds to everything). Random streams: the session's (3, 5, …), each
acquisition's (3, 6, index, …), beside ``rig_scan``'s own."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from server.devices.sim import artefact_covers as covers
from server.devices.sim.artefact_glare import ghost_depths, glint_db, glint_factor, mirror_rows
from server.devices.sim.artefact_lines import (
    MAX_WINDOW,
    LineProfile,
    add_windows,
    apply_lines,
    byte_table,
    cos_table,
    line_profile,
    merge,
    phase_table,
    session_pattern,
)
from server.devices.sim.artefacts import NO_ARTEFACTS, Artefacts
from server.devices.sim.ascan import AscanSynth
from server.devices.sim.oct_model import Material, OctPhysics, RayHits, SimBody
from server.devices.sim.realism import (
    SPECULAR_MATERIALS,
    CombinedHits,
    RigRealism,
    SessionLevels,
    focus_gate_db,
)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Rows = npt.NDArray[np.uint8] | npt.NDArray[np.float32]
#: A random generator for a spawn key (``RigScan._rng``).
RngFor = Callable[..., np.random.Generator]
#: Lays saturation streaks: (rows, row indices, clipped voxel per row (-1: none), noise
#: offsets).
Streak = Callable[[Rows, I64, I64, I64], None]


@dataclasses.dataclass(frozen=True)
class RenderContext:
    """What ``after_render`` needs of the rig's render of one set of rows (row r is A-scan
    ``sel[r]``)."""

    sel: I64
    synth: AscanSynth
    physics: OctPhysics
    """The render physics (the session's noise floor)."""
    session: SessionLevels
    gain: F64
    """Per row: the rig's signal gain (PSF coverage, focus, session, cover)."""
    surface: F64
    """Per row: the surface's speckle (and glint) factor."""
    noise_at: I64
    speckle_at: I64
    streak: Streak


class ArtefactScan:
    """The artefacts of one ``rig`` session."""

    def __init__(self, *, rng_for: RngFor, realism: RigRealism) -> None:
        self._rng_for = rng_for
        self.realism = realism
        self.artefacts: Artefacts = NO_ARTEFACTS
        """The situational artefacts (``set``); ``motion`` is for motion within a C-scan."""
        self._cos = cos_table(rng_for(5, 0))
        self._bins = phase_table(rng_for(5, 2))
        self._patterns: dict[tuple[int, float], LineProfile] = {}
        self._tables: dict[tuple[int, float], Any] = {}
        self._index = 0
        self._n_ascans = 0
        self.faces: covers.CoverFaces | None = None
        """The cover's faces of the last acquisition (None without a cover)."""
        self._glint_saturated = np.zeros(0, dtype=bool)
        self.saturated: tuple[I64, F64] = (np.zeros(0, np.int64), np.zeros(0))
        """Rows (of the last render) the rig saturated at a surface, and its depth (mm)."""

    def set(self, artefacts: Artefacts) -> None:
        """Take ``artefacts`` for the next acquisitions."""
        self.artefacts = artefacts
        self._patterns.clear()
        self._tables.clear()

    # --- before rendering ------------------------------------------------------------------

    def through_cover(
        self,
        c: CombinedHits,
        *,
        bodies: Sequence[tuple[SimBody, F64]],
        grid_mm: tuple[F64, F64],
        index: int,
        R_oct_level: F64 | None = None,
        offsets_mm: F64 | None = None,
    ) -> tuple[CombinedHits, F64]:
        """The cast's hits as the beam sees them through the cover (optically deeper) and
        the signal change (dB) of each; unchanged without a cover. ``R_oct_level``: which way
        is level (a liquid's surface keeps it); ``offsets_mm``: each A-scan's motion beyond
        ``bodies``' poses, which the cover follows as the sample does (``covers.cover_faces``)."""
        self._index, self._n_ascans = index, c.depth_mm.size
        cover = self.artefacts.cover
        if cover is None:
            self.faces = None
            return c, np.zeros(c.depth_mm.shape)
        T = next((T for b, T in bodies if b.name == "platform"), covers.default_T_oct_platform())
        cover = covers.resting_cover(
            cover, T_oct_platform=np.asarray(T), bodies=bodies, x_mm=grid_mm[0], y_mm=grid_mm[1]
        )
        self.faces = covers.cover_faces(
            cover,
            T_oct_platform=np.asarray(T),
            x_mm=grid_mm[0],
            y_mm=grid_mm[1],
            R_oct_level=R_oct_level,
            offsets_mm=offsets_mm,
        )
        depth, loss_db = covers.refract(c.depth_mm, self.faces, cover, self.realism)
        return dataclasses.replace(c, depth_mm=depth), loss_db

    def glints(
        self,
        c: CombinedHits,
        *,
        materials: Sequence[Material],
        camera_db: F64,
        speckle: F64,
    ) -> F64:
        """The factor on each A-scan's surface return that adds its glint; remembers which
        glints clip the camera (``camera_db``: focus and session brightness, dB; ``speckle``:
        the surface's speckle, ``bulk.surface_speckle``)."""
        factor = glint_factor(
            cos_incidence=c.cos_incidence,
            material_index=c.material_index,
            materials=tuple(materials),
            realism=self.realism,
        )
        specular = np.array([m.name in SPECULAR_MATERIALS for m in materials] + [False])
        level = glint_db(c.cos_incidence, self.realism) + camera_db
        with np.errstate(divide="ignore"):
            level += 10.0 * np.log10(speckle * c.fraction)
        self._glint_saturated = (
            specular[c.material_index] & (level >= self.realism.saturation_db)
        ).reshape(-1)
        return factor

    def glint_saturated(self, sel: I64) -> npt.NDArray[np.bool_]:
        """Rows ``sel`` whose glint clips the camera (all False before ``glints``)."""
        if len(self._glint_saturated) == 0:
            return np.zeros(len(sel), dtype=bool)
        return self._glint_saturated[sel]

    # --- after rendering -------------------------------------------------------------------

    def pattern(self, synth: AscanSynth) -> LineProfile:
        """The session's fixed pattern on ``synth``'s depth grid: the default residue (drawn
        once per session, the same on every grid) plus the artefacts' fixed lines."""
        key = (synth.nz, synth.dz_mm)
        cached = self._patterns.get(key)
        if cached is None:
            r = self.realism
            residue = session_pattern(
                self._rng_for(5, 1),
                nz=synth.nz,
                dz_mm=synth.dz_mm,
                sigma_mm=synth.sigma_mm,
                dc_db=r.dc_db,
                dc_decay_um=r.dc_decay_um,
                fpn_lines=r.fpn_lines,
                fpn_db=r.fpn_db,
            )
            given = [(line.depth_mm, line.db) for line in self.artefacts.fixed_lines]
            lines = line_profile(given, nz=synth.nz, dz_mm=synth.dz_mm, sigma_mm=synth.sigma_mm)
            cached = self._patterns[key] = merge(residue, lines)
        return cached

    def _phases(self, key: int, width: int, sel: I64) -> I64:
        hi = len(self._cos) - width
        rng = self._rng_for(6, self._index, key)
        return rng.integers(0, hi, size=max(self._n_ascans, len(sel)))[sel]

    def after_render(self, rows: Rows, hits: RayHits, ctx: RenderContext) -> None:
        """What lies on top of the rendered rows: the cover's faces (saturating where they
        face the beam), the mirror image, the harmonic ghosts, the fixed pattern."""
        ghosts: list[tuple[I64, F64]] = [self.saturated]
        if self.faces is not None and self.artefacts.cover is not None:
            ghosts.append(self._cover(rows, ctx))
        if self.artefacts.mirror:
            self._mirror(rows, hits, ctx)
        self._ghosts(rows, ghosts, ctx)
        profile = self.pattern(ctx.synth)
        if profile.empty:
            return
        key = (ctx.synth.nz, ctx.synth.dz_mm)
        table = self._tables.get(key) if rows.dtype == np.uint8 else None
        if table is None and rows.dtype == np.uint8:
            table = self._tables[key] = byte_table(profile, ctx.physics)
        hi = len(self._bins) - len(profile.voxels)
        rng = self._rng_for(6, self._index, 0)
        phase_at = rng.integers(0, hi, size=max(self._n_ascans, len(ctx.sel)))[ctx.sel]
        apply_lines(
            rows,
            profile,
            phase_bins=self._bins,
            phase_at=phase_at,
            physics=ctx.physics,
            table=table,
        )

    def _level(self, level_db: F64, z_mm: F64, ctx: RenderContext) -> tuple[F64, F64]:
        """(linear level on the rows' scale, dB at the camera) of returns at ``level_db``
        over the nominal floor and depth ``z_mm``: session, focus, roll-off at |z|."""
        camera = level_db + ctx.session.brightness_db + focus_gate_db(z_mm, self.realism)
        rolloff = ctx.physics.rolloff_db_per_mm * np.abs(z_mm)
        return 10.0 ** ((camera - rolloff - ctx.session.noise_floor_db) / 10.0), camera

    def _add(
        self,
        rows: Rows,
        r: I64,
        z: F64,
        level: F64,
        ctx: RenderContext,
        *,
        key: int,
        blur: float = 1.0,
    ) -> None:
        synth = ctx.synth
        sigma_psf = synth.sigma_psf_mm * blur
        sigma = math.sqrt(sigma_psf**2 + synth.dz_mm**2 / 12.0)
        add_windows(
            rows,
            row_index=r,
            z_mm=z,
            level=level,
            sigma_mm=sigma,
            sigma_psf_mm=synth.sigma_psf_mm,
            dz_mm=synth.dz_mm,
            cos_phase=self._cos,
            phase_at=self._phases(key, MAX_WINDOW, ctx.sel)[r],
            physics=ctx.physics,
        )

    def _cover(self, rows: Rows, ctx: RenderContext) -> tuple[I64, F64]:
        """The cover's faces on every row; returns the rows it saturated and where."""
        assert self.faces is not None and self.artefacts.cover is not None
        lines = covers.face_lines(self.faces, self.artefacts.cover, self.realism)
        nz, dz = ctx.synth.nz, ctx.synth.dz_mm
        rows_all = np.arange(len(ctx.sel))
        sat_r, sat_z = [], []
        for i, line in enumerate(lines):
            z = line.depth_mm.reshape(-1)[ctx.sel]
            level, camera = self._level(line.level_db.reshape(-1)[ctx.sel], z, ctx)
            if self.artefacts.mirror:  # what lies above zero delay folds back, blurred
                above = z < 0.0
                if above.any():
                    self._add(
                        rows,
                        rows_all[above],
                        -z[above],
                        level[above],
                        ctx,
                        key=10 + i,
                        blur=self.realism.mirror_blur,
                    )
            self._add(rows, rows_all, z, level, ctx, key=20 + i)
            # The camera clips whichever side of zero delay the face lies (its fringes are
            # the same); the clipped voxels are where the face shows: at |z| with the
            # mirror, nowhere for a face above zero delay without it (-1: streak only).
            clip = (camera >= self.realism.saturation_db) & (np.abs(z) < nz * dz)
            if clip.any():
                r, zc = rows_all[clip], z[clip]
                shown = (zc >= 0.0) | self.artefacts.mirror
                k = np.where(shown, np.floor(np.abs(zc) / dz), -1).astype(np.int64)
                ctx.streak(rows, r, k, ctx.noise_at[r])
                sat_r.append(r)
                sat_z.append(zc)
        if not sat_r:
            return np.zeros(0, np.int64), np.zeros(0)
        return np.concatenate(sat_r), np.concatenate(sat_z)

    def _mirror(self, rows: Rows, hits: RayHits, ctx: RenderContext) -> None:
        depth = hits.depth_mm.reshape(-1)[ctx.sel]
        mat = hits.material_index.reshape(-1)[ctx.sel]
        cos = hits.cos_incidence.reshape(-1)[ctx.sel].astype(np.float64)
        above = np.isfinite(depth) & (depth < 0.0)
        for m, material in enumerate(hits.materials):
            r = np.nonzero(above & (mat == m))[0]
            if len(r) == 0:
                continue
            mirror_rows(
                rows,
                row_index=r,
                z_mm=depth[r],
                cos_incidence=cos[r],
                gain=ctx.gain[r],
                surface=ctx.surface[r],
                material=material,
                synth=ctx.synth,
                physics=ctx.physics,
                realism=self.realism,
                speckle_at=ctx.speckle_at[r],
            )

    def _ghosts(self, rows: Rows, saturated: list[tuple[I64, F64]], ctx: RenderContext) -> None:
        """Each saturated return's harmonic ghost, ``ghost_db`` under the clip level."""
        r = np.concatenate([s[0] for s in saturated])
        if len(r) == 0:
            return
        z = ghost_depths(np.concatenate([s[1] for s in saturated]))
        level_db = np.full(len(r), self.realism.saturation_db + self.realism.ghost_db)
        rolloff = ctx.physics.rolloff_db_per_mm * z
        level = 10.0 ** ((level_db - rolloff - ctx.session.noise_floor_db) / 10.0)
        self._add(rows, r, z, level, ctx, key=30)
