"""The simulated rig: an OCT scanner above a hexapod that holds the sample.

It owns the scanner, the hexapod, the sample, its placement on the platform and the TRUE
hand-eye transform ``T_oct_base``. The controller never sees the truth: it gets
``calibration`` (a perturbed ``T_oct_base``, as after an imperfect hand-eye calibration) and
the hexapod's reported pose. ``true_T_oct_sample()`` is the ground truth, for tests and
benchmarks only.

Geometry of the default rig: the base frame has z up; the OCT looks down, so
``T_oct_base`` is a 180° turn about x (oct y = -base y, oct z = -base z) with the platform's
top centre (the hexapod's home pivot) under the middle of the field of view at 3.0 mm depth,
plus a small mounting misalignment. The sample does not lie on the platform's surface: like
the paper's insects it sits on a mount (a pin or a wax pedestal hidden beneath it), so the
platform shows up as clutter below it, or not at all when it is out of the depth range.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from server.devices.clock import SimulatedClock
from server.devices.presets import PRESETS, ScanPreset, get_preset
from server.devices.sim.artefacts import NO_ARTEFACTS, Artefacts, parse_artefacts
from server.devices.sim.changes import apply_changes
from server.devices.sim.hexapod import CompletedMove, SimulatedHexapod, T_from_q
from server.devices.sim.motion import MoveEnd, ScanMotion
from server.devices.sim.oct import MATERIALS, OctPhysics, SimBody, SimulatedOct, make_platform_body
from server.devices.sim.realism import Realism, RigRealism
from server.devices.sim.samples import SampleModel, procedural_sample
from server.geometry.transforms import FloatArray, invert_T, make_T, pose_to_T

#: Depth (mm) of the platform's top surface below the OCT frame's origin, hexapod at home.
PLATFORM_DEPTH_MM = 3.0


def default_T_oct_base() -> FloatArray:
    """The true hand-eye transform of the default simulated rig."""
    R_flip = Rotation.from_euler("x", 180.0, degrees=True)
    # A realistic mounting error of the scanner head: 1.5° about its axis, 0.3° of tilt.
    R_mount = Rotation.from_euler("zyx", [1.5, 0.3, -0.2], degrees=True)
    fov = PRESETS["full"].fov_mm
    return make_T((R_mount * R_flip).as_matrix(), [fov[0] / 2, fov[1] / 2, PLATFORM_DEPTH_MM])


@dataclasses.dataclass(frozen=True)
class CalibrationError:
    """How far the controller's hand-eye estimate is from the truth."""

    rotation_deg: float = 0.0
    """Angle of the rotation error (about a random axis)."""
    translation_mm: float = 0.0
    """Length of the translation error (in a random direction)."""
    seed: int = 0
    """Draws the axis and the direction."""

    def perturb(self, T_oct_base: npt.ArrayLike) -> FloatArray:
        rng = np.random.default_rng(self.seed)
        axis = rng.normal(size=3)
        direction = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        direction /= np.linalg.norm(direction)
        R_err = Rotation.from_rotvec(np.deg2rad(self.rotation_deg) * axis).as_matrix()
        return make_T(R_err, self.translation_mm * direction) @ np.asarray(T_oct_base, float)


class SimulatedRig:
    """Scanner + hexapod + sample + placement, with the ground truth kept apart.

    ``realtime``: its acquisitions and moves take their rig time in real time as well (the
    rig clock counts it either way), so that the server's loop is paced as on a real rig."""

    def __init__(
        self,
        *,
        preset: str | ScanPreset = "quarter",
        sample: str | SampleModel = "fly",
        seed: int | None = 0,
        calibration_error: CalibrationError = CalibrationError(),
        repeatability: bool = True,
        realtime: bool = False,
        physics: OctPhysics | None = None,
        T_oct_base: npt.ArrayLike | None = None,
        realism: Realism = "ideal",
        rig_realism: RigRealism = RigRealism(),
        artefacts: Artefacts | dict[str, Any] = NO_ARTEFACTS,
    ) -> None:
        self.preset = get_preset(preset) if isinstance(preset, str) else preset
        self.T_oct_base_true = (
            default_T_oct_base() if T_oct_base is None else np.asarray(T_oct_base, dtype=np.float64)
        )
        self.calibration_error = calibration_error
        self.calibration: FloatArray = calibration_error.perturb(self.T_oct_base_true)
        """The controller's estimate of ``T_oct_base`` (hand-eye calibration)."""
        self.clock = SimulatedClock()
        """Rig time, shared by the scanner (acquisitions) and the hexapod (moves)."""
        self.hexapod = SimulatedHexapod(
            seed=None if seed is None else seed + 1,
            repeatability=repeatability,
            realtime=realtime,
            clock=self.clock,
            settle=self._settle_wait,
        )
        self.platform_body = make_platform_body(seed=0 if seed is None else seed)
        self.realism: Realism = realism
        """``ideal`` or ``rig`` (SPEC §4): the scanner's image model and the rig's vibration
        and drift (``server.devices.sim.realism``)."""
        self._seed = seed
        self._sessions = 0
        self._rig_realism = rig_realism
        self.scanner = SimulatedOct(
            self,
            preset=self.preset,
            physics=physics or OctPhysics(),
            seed=seed,
            clock=self.clock,
            realism=realism,
            rig_realism=rig_realism,
            realtime=realtime,
        )
        self.set_artefacts(artefacts)
        self._sample: SampleModel = procedural_sample("fly")
        self._sample_body: SimBody = self._body_for(self._sample)
        self.T_platform_mesh: FloatArray = np.eye(4)
        """Placement: where the sample's mesh sits on the platform (what a person did)."""
        self.set_sample(sample)
        fov = self.preset.fov_mm
        self.place_sample(T_oct_sample=make_T(t=[fov[0] / 2, fov[1] / 2, 1.0]))

    # -- the scene, for the OCT simulator ---------------------------------------------------
    def bodies_in_oct(self) -> list[tuple[SimBody, FloatArray]]:
        T_oct_platform = self.true_T_oct_platform()
        return [
            (self.platform_body, T_oct_platform),
            (self._sample_body, T_oct_platform @ self.T_platform_mesh),
        ]

    def R_oct_level(self) -> FloatArray:
        """Which way is level, in the oct frame: the base's frame (it stands level, z up),
        which a liquid's free surface keeps whatever the platform's tilt."""
        return np.asarray(self.T_oct_base_true[:3, :3], dtype=np.float64)

    def set_motion(self, overrides: Mapping[str, Any] | None) -> ScanMotion:
        """The motion within the scanner's C-scans from now on: the rig's defaults
        (``RigRealism.motion``) with a trial's ``artefacts.motion`` keys (``vibration_um``,
        ``vibration_hz``, ``settle_um``, ``creep_um_per_min``, ...) over them; None: the
        defaults. Raises ValueError (in words) for an unknown key or a negative value."""
        motion = self._rig_realism.motion.with_overrides(overrides)
        self.scanner.set_motion(motion)
        return motion

    def last_move_oct(self) -> MoveEnd | None:
        """The hexapod's last move as the scanner sees it (``sim.motion.MotionSource``): the
        end of its travel on the rig clock and how far it took the sample's centre."""
        move = self.hexapod.last_move
        return None if move is None else self._move_oct(move)

    def _settle_wait(self, move: CompletedMove) -> float:
        """The controller's settling wait after ``move`` (the hexapod's ``settle``): at
        ``rig`` the time its ringing (``sim.motion.settle_mm``: the smaller of ``settle_um``
        and the move's length at the sample, decaying by ``settle_tau_s``) takes to fall
        within the on-target window (the repeatability, ±0.5 µm), at most the profile's
        fixed ``settle_s``, which the default decay takes from 4 µm; at ``ideal``, which has
        no ringing, that fixed wait."""
        profile = self.hexapod.profile
        if self.realism != "rig":
            return profile.settle_s
        motion = self.scanner.motion
        length_mm = float(np.linalg.norm(self._move_oct(move).displacement_oct_mm))
        amp_mm = min(motion.settle_um / 1000.0, length_mm)
        window_mm = profile.repeatability_mm
        if amp_mm <= window_mm or motion.settle_tau_s <= 0.0:
            return 0.0
        return min(profile.settle_s, motion.settle_tau_s * math.log(amp_mm / window_mm))

    def _move_oct(self, move: CompletedMove) -> MoveEnd:
        centre = self.T_platform_mesh @ self._sample.T_mesh_sample[:, 3]
        ends = [
            (self.T_oct_base_true @ T_from_q(q, pivot_mm=move.pivot_mm) @ centre)[:3]
            for q in (move.q_start, move.q_end)
        ]
        return MoveEnd(end_s=move.end_s, displacement_oct_mm=ends[1] - ends[0])

    def new_session(self, *, seed: int | None = None) -> None:
        """The scanner switched off and on again, as between a reference biopsy and its
        follow-up days or weeks later (``SimulatedOct.new_session``): at ``rig`` realism its
        own brightness and noise floor (each ±6 dB), noise, drift direction and vibration; the
        optics and the sample's speckle stay, as do the rig clock, the hexapod, the sample,
        its placement and the calibration. ``seed``: default, this rig's next session (drawn
        from the rig's seed, so a seeded rig replays)."""
        self._sessions += 1
        if seed is None and self._seed is not None:
            sequence = np.random.SeedSequence(self._seed, spawn_key=(9, self._sessions))
            seed = int(sequence.generate_state(1)[0])
        self.scanner.new_session(seed=seed)

    @property
    def artefacts(self) -> Artefacts:
        """What the scanner's volumes show of the situation (``set_artefacts``)."""
        return self.scanner.artefacts

    def set_artefacts(self, artefacts: Artefacts | dict[str, Any]) -> None:
        """The situational artefacts from the next acquisition on (a cover, fixed lines, the
        mirror, motion: ``server.devices.sim.artefacts``), kept across sessions; at ``rig``
        realism only (ValueError at ``ideal``; pydantic's ValidationError for a bad spec)."""
        self.scanner.set_artefacts(parse_artefacts(artefacts))

    # -- the sample and its placement -------------------------------------------------------
    @property
    def sample(self) -> SampleModel:
        return self._sample

    def set_sample(self, sample: str | SampleModel) -> None:
        """Swap the sample on the mount, keeping its placement."""
        self._sample = procedural_sample(sample) if isinstance(sample, str) else sample
        self._sample_body = self._body_for(self._sample)

    @staticmethod
    def _body_for(sample: SampleModel) -> SimBody:
        material = MATERIALS.get(sample.kind, MATERIALS["tissue"])
        return SimBody(name=sample.name, mesh=sample.mesh, material=material)

    def changed_sample(
        self, change: Any, *, sample: str | SampleModel | None = None
    ) -> SampleModel:
        """``sample`` (default: the one on the mount, or its reference when it is changed
        already) after the change list ``change`` (see ``server.devices.sim.changes``). Raises
        pydantic's ValidationError for a bad spec, ValueError when nothing visible is left."""
        if sample is not None:
            base = procedural_sample(sample) if isinstance(sample, str) else sample
        else:
            base = self._sample if self._sample.change is None else self._sample.change.reference
        return apply_changes(base, change) if change else base

    def place_sample(
        self,
        *,
        T_oct_sample: npt.ArrayLike,
        sample: str | SampleModel | None = None,
        change: Any = None,
    ) -> FloatArray:
        """A person puts the sample back so that its frame is at ``T_oct_sample`` with the
        hexapod where it is now; ``change`` (a change list) makes it a changed sample first
        (``changed_sample``), placed by its TRUE frame. Returns the true pose that was set."""
        if change:
            sample = self.changed_sample(change, sample=sample)
        if sample is not None:
            self.set_sample(sample)
        T_oct_mesh = np.asarray(T_oct_sample, dtype=np.float64) @ invert_T(
            self._sample.T_mesh_sample
        )
        self.T_platform_mesh = invert_T(self.true_T_oct_platform()) @ T_oct_mesh
        return self.true_T_oct_sample()

    def place_sample_at_pose(
        self, pose: npt.ArrayLike, *, sample: str | SampleModel | None = None, change: Any = None
    ) -> FloatArray:
        """``place_sample`` with table2.json's 6-vector (t mm, θu deg)."""
        return self.place_sample(T_oct_sample=pose_to_T(pose), sample=sample, change=change)

    def place_sample_randomly(
        self,
        *,
        seed: int | None = None,
        sample: str | SampleModel | None = None,
        change: Any = None,
    ) -> FloatArray:
        """A random placement within the ranges of the paper's trials (centroid 2–6 x 2–7 x
        0.6–1.6 mm, rotation up to 20°), so the whole sample stays in view."""
        rng = np.random.default_rng(seed)
        t = rng.uniform([2.5, 2.5, 0.7], [5.5, 6.5, 1.5])
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        rotvec_deg = axis * rng.uniform(0.0, 20.0)
        pose = np.concatenate([t, rotvec_deg])
        return self.place_sample_at_pose(pose, sample=sample, change=change)

    # -- ground truth (tests and benchmarks only) -------------------------------------------
    def true_T_oct_platform(self) -> FloatArray:
        return self.T_oct_base_true @ self.hexapod.true_T_base_platform()

    def true_T_oct_sample(self) -> FloatArray:
        """Where the sample's true frame is: for a changed sample, the rigid motion of its
        material (its model's ``T_mesh_sample``), never its own PCA frame. At ``rig``
        realism it includes the thermal drift so far (the scanner sees the scene moved by it;
        the per-acquisition vibration is zero-mean jitter and is left out)."""
        T = self.true_T_oct_platform() @ self.T_platform_mesh @ self._sample.T_mesh_sample
        if self.realism == "rig":
            T = T.copy()
            T[:3, 3] += self.scanner.drift_mm()
        return T

    def true_scale_change_pct(self) -> float | None:
        """How much the sample on the mount grew (> 0) or shrank (< 0) since its reference,
        in % of the material's RMS radius; None when it is unchanged or only lost material."""
        change = self._sample.change
        return None if change is None else change.scale_change_pct
