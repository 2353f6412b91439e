"""``bench_static_noise``: how much the pose estimates of a sample that does not move scatter
from one acquisition to the next (the paper's first trial's pose, the default rig)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from server.devices.sim.realism import Realism, RigRealism
from server.geometry.transforms import FloatArray

if TYPE_CHECKING:  # the benchmark imports the pipeline when it runs, not before
    from server.estimation.estimator import Method

#: Both methods, each with an estimator of its own over the same volumes.
METHODS: tuple[Method, ...] = ("pca", "pca+icp")


def bench_static_noise(
    *,
    preset: str = "half",
    sample: str = "fly",
    volumes: int = 20,
    seed: int = 0,
    realism: Realism = "rig",
    rig_realism: RigRealism | None = None,
) -> dict[str, Any]:
    """Static-sample estimate noise: the std over ``volumes`` acquisitions of a sample that
    does not move (the paper's first trial's pose) of the ``pca`` and ``pca+icp`` estimates,
    t in µm and θu in °, against a reference from one more volume. ``t_std_um_less_offset``
    takes out the rig's own rigid offset of each acquisition (vibration and drift: real
    motion of the scene, which a good estimator follows). A failed estimate is counted."""
    from server.devices.sim.rig import CalibrationError, SimulatedRig
    from server.estimation.estimator import PoseEstimator, make_reference
    from server.estimation.segmentation import SegmentationParams
    from server.geometry.transforms import T_to_pose
    from server.servo.observe import acquire

    rig = SimulatedRig(
        preset=preset,
        sample=sample,
        seed=seed,
        calibration_error=CalibrationError(1.0, 0.2),
        realism=realism,
        rig_realism=rig_realism or RigRealism(),
    )
    params = SegmentationParams()
    rig.place_sample_at_pose([4.0, 4.5, 1.0, 5.0, -3.0, 10.0])
    scan = acquire(scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration)
    hint = scan.hint
    reference = make_reference(scan.volume, params=params, platform_plane_hint=hint)
    del scan
    poses: dict[Method, list[FloatArray]] = {m: [] for m in METHODS}
    offsets: dict[Method, list[FloatArray]] = {m: [] for m in METHODS}
    failed = dict.fromkeys(METHODS, 0)
    # One estimator per method for the series, as the loop holds one for a run (it holds the
    # noise floor's threshold while the floor stays put).
    estimators = {m: PoseEstimator(method=m, params=params, reference=reference) for m in METHODS}
    for _ in range(volumes):
        volume = rig.scanner.acquire()
        offset_mm = np.array(volume.metadata.get("rigid_offset_um", [0.0] * 3)) / 1000.0
        for method, estimator in estimators.items():
            try:
                est = estimator.estimate(volume, platform_plane_hint=hint)
            except ValueError:  # too few points, a degenerate cloud: counted, not hidden
                failed[method] += 1
                continue
            poses[method].append(T_to_pose(est.T_oct_sample))
            offsets[method].append(offset_mm)
        del volume
    out: dict[str, Any] = {"preset": preset, "sample": sample, "realism": realism}
    for method in METHODS:
        out[method] = _scatter(poses[method], offsets[method], failed=failed[method])
    return out


def _scatter(
    poses: list[FloatArray], offsets_mm: list[FloatArray], *, failed: int
) -> dict[str, Any]:
    """One method's figures: its estimates' std (t in µm, with and without the rig's own
    offset of each acquisition; θu in °)."""
    if not poses:
        return {"n": 0, "failed": failed}
    a = np.array(poses)
    t_less = a[:, :3] - np.array(offsets_mm)
    return {
        "n": len(a),
        "failed": failed,
        "t_std_um": (a[:, :3].std(axis=0) * 1000.0).round(3).tolist(),
        "t_std_um_less_offset": (t_less.std(axis=0) * 1000.0).round(3).tolist(),
        "theta_u_std_deg": a[:, 3:].std(axis=0).round(4).tolist(),
    }
