"""A kinematic rig for the loop's tests: a simulated hexapod with a sample rigidly on it, a
'scanner' that returns an empty volume and an 'estimator' that reads the ground truth (a fault
may be injected), so the loop's logic is tested apart from the imaging; and ``make_loop``."""

from __future__ import annotations

import datetime as dt

import numpy as np

from server.data import paper_trials
from server.devices.interfaces import DeviceError, DeviceState, Volume
from server.devices.presets import PRESETS, ScanPreset, lateral_pattern
from server.devices.sim.hexapod import SimulatedHexapod
from server.devices.sim.rig import CalibrationError, default_T_oct_base
from server.estimation.estimator import PoseEstimate, PoseQuality
from server.geometry.transforms import T_to_pose, invert_T, pose_to_T
from server.servo.loop import Reference, ServoLoop, ServoParams
from server.servo.safety import SafetyEnvelope

TRIALS = paper_trials()


class KinematicRig:
    """Hexapod + a sample rigidly on it; the 'scanner' returns an empty volume and the
    'estimator' the true pose (optionally with a fault injected)."""

    name = "kinematic"
    simulated = True
    connected = True
    state = DeviceState.READY
    shape = (2, 2, 2)
    voxel_size_um = (20.0, 20.0, 3.46)

    def __init__(self, initial_pose: list[float]) -> None:
        self.hexapod = SimulatedHexapod(seed=3)
        self.T_oct_base = default_T_oct_base()
        T_oct_platform = self.T_oct_base @ self.hexapod.true_T_base_platform()
        self.T_platform_sample = invert_T(T_oct_platform) @ pose_to_T(initial_pose)
        self.n_points = 5000
        self.touches_border = False
        self.fail_acquire_at: int | None = None
        self.acquired = 0

    def true_T_oct_sample(self) -> np.ndarray:
        return self.T_oct_base @ self.hexapod.true_T_base_platform() @ self.T_platform_sample

    def acquire(self) -> Volume:
        self.acquired += 1
        if self.fail_acquire_at is not None and self.acquired >= self.fail_acquire_at:
            raise DeviceError("scanner timed out")
        return Volume(np.zeros(self.shape, np.uint8), self.voxel_size_um, dt.datetime.now(dt.UTC))

    # the estimator's interface
    def estimate(self, volume, *, platform_plane_hint=None, previous_T_oct_sample=None, **_):
        quality = PoseQuality(
            n_points=self.n_points,
            eigenvalues_mm2=np.array([3.0, 1.0, 0.1]),
            eigen_ratios=np.array([3.0, 10.0]),
            degenerate=False,
            touches_fov_border=self.touches_border,
            icp_fitness=None,
            icp_rmse_mm=None,
        )
        return PoseEstimate(
            T_oct_sample=self.true_T_oct_sample(),
            quality=quality,
            points_mm=np.zeros((self.n_points, 3)),  # the kept cloud the loop counts
            method="truth",
            timings_s={"total": 0.0},
        )


def make_loop(
    rig: KinematicRig,
    reference_pose,
    *,
    calib=CalibrationError(1.0, 0.2, 7),
    safety: SafetyEnvelope = SafetyEnvelope(),
    **kw,
):
    return ServoLoop(
        scanner=rig,  # type: ignore[arg-type]
        hexapod=rig.hexapod,
        T_oct_base_estimate=calib.perturb(rig.T_oct_base),
        reference=Reference(T_oct_sample=pose_to_T(reference_pose), estimator=rig),  # type: ignore[arg-type]
        params=ServoParams(acquire_followup=False, **kw),
        safety=safety,
    )


#: The full grid and a coarse pattern of it (4x fewer A-scans per axis).
FULL = PRESETS["full"]
COARSE = lateral_pattern(FULL, 4)


class PatternKinematicRig(KinematicRig):
    """The kinematic rig with scan patterns: the 'estimator' reads the truth plus noise of the
    pattern the volume was taken on; it remembers the pattern of every scan."""

    def __init__(self, initial_pose, *, noise: dict[str, tuple[float, float]]) -> None:
        super().__init__(initial_pose)
        self.patterns = (FULL, COARSE)
        self.noise = noise
        self.scans: list[str] = []
        self.rng = np.random.default_rng(5)
        self.border_beyond_mm: tuple[np.ndarray, float] | None = None
        """(a centroid, a distance): the cloud touches the border while farther from it."""

    def acquire(self) -> Volume:
        self.scans.append(FULL.name)
        return super().acquire()

    def acquire_pattern(self, pattern: ScanPreset) -> Volume:
        self.scans.append(pattern.name)
        return super().acquire()

    def estimate(self, volume, *, platform_plane_hint=None, previous_T_oct_sample=None, **_):
        est = super().estimate(volume)
        sigma_mm, sigma_deg = self.noise[self.scans[-1]]
        pose = T_to_pose(est.T_oct_sample)
        pose = pose + np.concatenate(
            [self.rng.normal(0, sigma_mm, 3), self.rng.normal(0, sigma_deg, 3)]
        )
        T = pose_to_T(pose)
        border = False
        if self.border_beyond_mm is not None:
            centre, distance = self.border_beyond_mm
            border = bool(np.linalg.norm(est.T_oct_sample[:3, 3] - centre) > distance)
        q = est.quality.__class__(**{**est.quality.__dict__, "touches_fov_border": border})
        return est.__class__(**{**est.__dict__, "T_oct_sample": T, "quality": q})


QUIET = {"full": (0.0002, 0.002), "full/4": (0.01, 0.1)}
