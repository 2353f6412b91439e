"""Benchmarks (``octservo bench …``)."""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from server.devices.presets import get_preset
from server.devices.sim.oct import MATERIALS, SimBody, SimulatedOct, make_platform_body
from server.devices.sim.realism import Realism, RigRealism
from server.geometry.transforms import FloatArray, make_T


def bench_sim(
    *,
    preset: str = "full",
    runs: int = 5,
    seed: int = 0,
    hold: bool = False,
    realism: Realism = "ideal",
) -> dict[str, Any]:
    """Time the OCT simulator on a realistic scene: the platform (holes, dust, tape) 1.5 mm
    deep under the middle of the field of view, slightly tilted, with a 3.2 x 2.2 x 1.2 mm
    tissue ellipsoid on it. One warm-up acquisition, then ``runs`` timed ones.

    ``hold``: keep every volume (as a recorder would), so that each acquisition must write
    fresh memory instead of reusing a released buffer; first-touch page faults then dominate
    (and vary with the machine). ``realism``: the scanner's level (``rig`` casts one grid of
    rays per sub-ray of the lateral PSF)."""
    scan = get_preset(preset)
    fov = scan.fov_mm
    # Platform top +z up, seen from above: a 180° turn about x, tilted by 2°, turned by 17°.
    flip = np.diag([1.0, -1.0, -1.0])
    tilt = Rotation.from_euler("xyz", [2.0, -1.0, 17.0], degrees=True).as_matrix()
    T_oct_platform = make_T(flip @ tilt, [fov[0] / 2, fov[1] / 2, 1.5])
    blob = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=40)
    blob.vertices = o3d.utility.Vector3dVector(np.asarray(blob.vertices) * [1.6, 1.1, 0.6])
    tissue = SimBody("tissue", blob, MATERIALS["tissue"])
    bodies = [
        (make_platform_body(seed=seed), T_oct_platform),
        (tissue, T_oct_platform @ make_T(t=[0.3, -0.2, 0.55])),
    ]
    scanner = SimulatedOct(_Scene(bodies), preset=scan, seed=seed, realism=realism)
    scanner.acquire()
    times: list[float] = []
    held = []
    for _ in range(runs):
        t0 = time.perf_counter()
        volume = scanner.acquire()
        times.append(time.perf_counter() - t0)
        if hold:
            held.append(volume)
        del volume  # else, as a servo loop does, the scanner may reuse its buffer
    hits = scanner.last_hits
    return {
        "preset": scan.name,
        "realism": realism,
        "shape": list(scan.shape),
        "runs": runs,
        "hold": hold,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "hit_fraction": float(np.isfinite(hits.depth_mm).mean()) if hits else 0.0,
        "real_device_s": round(scan.shape[0] * scan.shape[1] / 76_000.0, 3),  # 76 kHz A-scans
    }


class _Scene:
    def __init__(self, bodies: Sequence[tuple[SimBody, FloatArray]]) -> None:
        self._bodies = bodies

    def bodies_in_oct(self) -> Sequence[tuple[SimBody, FloatArray]]:
        return self._bodies


@dataclasses.dataclass(frozen=True)
class _PoseScene:
    """The pose benchmarks' scene: the default rig (1° / 0.2 mm hand-eye error), its reference
    taken 0.2 mm and 2° from the paper's first trial's pose, the sample put back there."""

    rig: Any
    params: Any
    hint: Any
    reference: Any
    jit_s: float
    """The numba kernels' compile (or cache load), reported apart: never in a run."""

    @classmethod
    def make(
        cls, *, preset: str, sample: str, seed: int, realism: str, icp_params: Any = None
    ) -> _PoseScene:
        from server.devices.sim.rig import CalibrationError, SimulatedRig
        from server.estimation import kernels
        from server.estimation.estimator import make_reference
        from server.estimation.segmentation import SegmentationParams
        from server.servo.observe import acquire

        jit_s = kernels.warm_up()  # every stage's, ICP's too: none compiles in a timed run
        rig = SimulatedRig(
            preset=preset,
            sample=sample,
            seed=seed,
            calibration_error=CalibrationError(1.0, 0.2),
            realism=realism,  # type: ignore[arg-type]
        )
        params = SegmentationParams()
        pose = np.array([4.0, 4.5, 1.0, 5.0, -3.0, 10.0])
        rig.place_sample_at_pose(pose + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 2.0]))
        scan = acquire(
            scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration
        )
        reference = make_reference(
            scan.volume, params=params, platform_plane_hint=scan.hint, icp_params=icp_params
        )
        rig.place_sample_at_pose(pose)
        return cls(rig=rig, params=params, hint=scan.hint, reference=reference, jit_s=jit_s)


def bench_pose(
    *, preset: str = "full", runs: int = 10, sample: str = "fly", seed: int = 0
) -> dict[str, Any]:
    """Time the pose pipeline per stage on simulated C-scans of ``sample`` on the default rig
    (the paper's first trial's pose, 1° / 0.2 mm hand-eye error): the paper's ``pca`` and our
    ``pca+icp`` (against a reference taken 0.2 mm and 2° away). Medians in seconds."""
    from server.estimation.estimator import PoseEstimator

    scene = _PoseScene.make(preset=preset, sample=sample, seed=seed, realism="ideal")
    rig, params, hint, reference, jit_s = (
        scene.rig,
        scene.params,
        scene.hint,
        scene.reference,
        scene.jit_s,
    )
    out: dict[str, Any] = {
        "preset": preset,
        "sample": sample,
        "runs": runs,
        "jit_warmup_s": round(jit_s, 2),
        "methods": {},
    }
    for method in ("pca", "pca+icp"):
        estimator = PoseEstimator(method=method, params=params, reference=reference)
        stages: dict[str, list[float]] = {}
        previous = None
        for i in range(runs + 1):
            volume = rig.scanner.acquire()
            est = estimator.estimate(
                volume, platform_plane_hint=hint, previous_T_oct_sample=previous
            )
            previous = est.T_oct_sample
            del volume
            if i == 0:
                continue  # warm-up (thread pools, first-touch memory)
            for name, value in est.timings_s.items():
                stages.setdefault(name, []).append(value)
        out["methods"][method] = {
            "median_s": {k: statistics.median(v) for k, v in stages.items()},
            "n_points": est.quality.n_points,
        }
    return out


def bench_pipeline(
    *,
    preset: str = "full",
    method: str = "pca",
    runs: int = 10,
    realism: str = "rig",
    sample: str = "fly",
    seed: int = 0,
    icp_params: Any = None,
) -> dict[str, Any]:
    """Per full C-scan: the pose pipeline's compute (``method``) against one ``numpy`` pass
    (``volume.max()``) over the same volume, measured in the same run, with the stages and
    the process's peak RSS (issue 11's ratio targets: surface + segmentation within 2.5x a
    pass, ``pca+icp`` within 4x).

    What the figure is: the sample held still, each estimate warm-started from the last one
    (``previous_T_oct_sample``, as the servo loop passes it); the first, cold one (no
    previous estimate: ``pca+icp`` tries the PCA frame and its flips) is a warm-up, not
    counted, and ``cold_median_ms`` times that case apart. ``patterns``: the compute per
    pattern the fast strategy scans against that pattern's acquisition time (issue 11: at
    most 25 %), held still and stepped between scans as the loop does (``moving_ms``: the
    previous estimate is then one move old). ``icp_params``: the reference's ICP parameters
    (``IcpParams(fast=False)``: the full ICP path, for comparison)."""
    from server.bench.live import machine_info, peak_rss_mb
    from server.estimation.estimator import PoseEstimator

    scene = _PoseScene.make(
        preset=preset, sample=sample, seed=seed, realism=realism, icp_params=icp_params
    )
    rig, params, hint, reference, jit_s = (
        scene.rig,
        scene.params,
        scene.hint,
        scene.reference,
        scene.jit_s,
    )
    estimator = PoseEstimator(method=method, params=params, reference=reference)  # type: ignore[arg-type]
    totals: list[float] = []
    passes: list[float] = []
    stages: dict[str, list[float]] = {}
    previous = None
    for i in range(runs + 1):
        volume = rig.scanner.acquire()
        t0 = time.perf_counter()
        volume.data.max()
        numpy_pass = time.perf_counter() - t0
        t0 = time.perf_counter()
        est = estimator.estimate(volume, platform_plane_hint=hint, previous_T_oct_sample=previous)
        total = time.perf_counter() - t0
        previous = est.T_oct_sample
        del volume
        if i == 0:
            continue  # warm-up (thread pools, first-touch memory)
        totals.append(total)
        passes.append(numpy_pass)
        for name, value in est.timings_s.items():
            stages.setdefault(name, []).append(value)
    n_points = est.quality.n_points
    cold: list[float] = []
    for _ in range(min(runs, 3)):
        volume = rig.scanner.acquire()
        cold.append(estimator.estimate(volume, platform_plane_hint=hint).timings_s["total"])
        del volume
    median_ms = statistics.median(totals) * 1000.0
    pass_ms = statistics.median(passes) * 1000.0
    return {
        "preset": preset,
        "method": method,
        "realism": realism,
        "sample": sample,
        "runs": runs,
        "median_ms": round(median_ms, 2),
        "p90_ms": round(float(np.percentile(totals, 90)) * 1000.0, 2),
        "numpy_pass_ms": round(pass_ms, 2),
        "ratio_to_numpy_pass": round(median_ms / pass_ms, 2),
        "stages_ms": {k: round(statistics.median(v) * 1000.0, 2) for k, v in stages.items()},
        "cold_median_ms": round(statistics.median(cold) * 1000.0, 2),
        "patterns": _pattern_compute(scene, method=method, runs=runs),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "n_points": n_points,
        "jit_warmup_s": round(jit_s, 2),
        "machine": machine_info(),
    }


def _pattern_compute(scene: _PoseScene, *, method: str, runs: int) -> list[dict[str, Any]]:
    """Compute per estimate on each pattern the fast strategy scans (its coarse one, the
    reference's and a window of it around the sample), held still and stepped between scans
    (±0.2 mm, ±1°, alternately, the previous estimate one move old as in the loop), against
    the pattern's acquisition time."""
    from server.estimation.estimator import PoseEstimator
    from server.servo.observe import observe
    from server.servo.strategy import FastPlan

    rig, scanner = scene.rig, scene.rig.scanner
    own = scanner.patterns[0]
    plan = FastPlan(
        patterns=scanner.patterns,
        reference_pattern=own,
        tol_t_mm=0.005,
        tol_r_deg=0.05,
        regions=True,
    )
    out = []
    patterns = [p for p in (plan.coarse, own) if p is not None]
    for pattern in patterns:
        figures: dict[str, float] = {}
        for case in ("held", "moving"):
            estimator = PoseEstimator(method=method, params=scene.params, reference=scene.reference)  # type: ignore[arg-type]
            times: list[float] = []
            previous = None
            sign = 0.0
            for i in range(min(runs, 5) + 1):
                if case == "moving" and i > 0:
                    sign = 1.0 if sign <= 0.0 else -1.0
                    _step(rig, sign)
                est = observe(
                    scanner=scanner,
                    hexapod=rig.hexapod,
                    T_oct_base_estimate=rig.calibration,
                    estimator=estimator,
                    pattern=pattern,
                    previous=previous,
                ).estimate  # the volume released, as the loop does
                previous = est.T_oct_sample
                if i > 0:
                    times.append(est.timings_s["total"])
            if sign > 0.0:
                _step(rig, -1.0)  # back where it started
            figures[case] = statistics.median(times)
        if pattern == own:
            plan.see(est.points_mm)  # the window the plan takes around the sample, last
            if plan.window is not None:
                patterns.append(plan.window)
        acq_s = scanner.timing.acquisition_s(pattern.shape)
        worst = max(figures.values())
        out.append(
            {
                "pattern": pattern.name,
                "shape": list(pattern.shape),
                "acquisition_s": round(acq_s, 3),
                "held_ms": round(figures["held"] * 1000.0, 2),
                "moving_ms": round(figures["moving"] * 1000.0, 2),
                "pct_of_acquisition": round(100.0 * worst / acq_s, 1),
            }
        )
    return out


def _step(rig: Any, sign: float) -> None:
    rig.hexapod.move_relative(translation_mm=[0.2 * sign, 0.0, 0.0], rotation_deg=[0, 0, sign])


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
    poses: dict[str, list[FloatArray]] = {"pca": [], "pca+icp": []}
    offsets: dict[str, list[FloatArray]] = {"pca": [], "pca+icp": []}
    failed = dict.fromkeys(poses, 0)
    # One estimator per method for the series, as the loop holds one for a run (it holds the
    # noise floor's threshold while the floor stays put).
    estimators = {m: PoseEstimator(method=m, params=params, reference=reference) for m in poses}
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
    for method, p in poses.items():
        if not p:
            out[method] = {"n": 0, "failed": failed[method]}
            continue
        a = np.array(p)
        t_less = a[:, :3] - np.array(offsets[method])
        out[method] = {
            "n": len(a),
            "failed": failed[method],
            "t_std_um": (a[:, :3].std(axis=0) * 1000.0).round(3).tolist(),
            "t_std_um_less_offset": (t_less.std(axis=0) * 1000.0).round(3).tolist(),
            "theta_u_std_deg": a[:, 3:].std(axis=0).round(4).tolist(),
        }
    return out
