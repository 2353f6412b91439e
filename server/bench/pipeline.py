"""Benchmarks (``octservo bench …``): the pose pipeline's compute per C-scan (``bench_pose``,
``bench_pipeline``, its share of each pattern's acquisition time); the simulator's speed
(``sim_speed.bench_sim``) and the static-sample estimate noise
(``static_noise.bench_static_noise``) are their own modules, named here too."""

from __future__ import annotations

import dataclasses
import statistics
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from server.bench.sim_speed import bench_sim
from server.bench.static_noise import bench_static_noise
from server.devices.sim.realism import Realism
from server.geometry.transforms import FloatArray

__all__ = ["bench_pipeline", "bench_pose", "bench_sim", "bench_static_noise"]

if TYPE_CHECKING:  # the pose benchmarks import the pipeline when they run, not before
    from server.devices.sim.rig import SimulatedRig
    from server.estimation.estimator import Method, PoseEstimator
    from server.estimation.icp import IcpParams, ReferenceModel
    from server.estimation.segmentation import SegmentationParams


@dataclasses.dataclass(frozen=True)
class _PoseScene:
    """The pose benchmarks' scene: the default rig (1° / 0.2 mm hand-eye error), its reference
    taken 0.2 mm and 2° from the paper's first trial's pose, the sample put back there."""

    rig: SimulatedRig
    params: SegmentationParams
    hint: tuple[FloatArray, FloatArray]
    """The platform plane hint of the reference's acquisition (the sample stays put)."""
    reference: ReferenceModel
    jit_s: float
    """The numba kernels' compile (or cache load), reported apart: never in a run."""

    @classmethod
    def make(
        cls,
        *,
        preset: str,
        sample: str,
        seed: int,
        realism: Realism,
        icp_params: IcpParams | None = None,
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
            realism=realism,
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
    methods: tuple[Method, ...] = ("pca", "pca+icp")
    for method in methods:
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
    method: Method = "pca",
    runs: int = 10,
    realism: Realism = "rig",
    sample: str = "fly",
    seed: int = 0,
    icp_params: IcpParams | None = None,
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
    estimator = PoseEstimator(method=method, params=scene.params, reference=scene.reference)
    warm = _warm_series(scene, estimator, runs=runs)
    cold = _cold_series(scene, estimator, runs=min(runs, 3))
    median_ms = statistics.median(warm.totals_s) * 1000.0
    pass_ms = statistics.median(warm.passes_s) * 1000.0
    return {
        "preset": preset,
        "method": method,
        "realism": realism,
        "sample": sample,
        "runs": runs,
        "median_ms": round(median_ms, 2),
        "p90_ms": round(float(np.percentile(warm.totals_s, 90)) * 1000.0, 2),
        "numpy_pass_ms": round(pass_ms, 2),
        "ratio_to_numpy_pass": round(median_ms / pass_ms, 2),
        "stages_ms": {k: round(statistics.median(v) * 1000.0, 2) for k, v in warm.stages_s.items()},
        "cold_median_ms": round(statistics.median(cold) * 1000.0, 2),
        "patterns": _pattern_compute(scene, method=method, runs=runs),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "n_points": warm.n_points,
        "jit_warmup_s": round(scene.jit_s, 2),
        "machine": machine_info(),
    }


@dataclasses.dataclass(frozen=True)
class _Series:
    """Warm-started estimates of a still sample, each beside a numpy pass over its volume."""

    totals_s: list[float]
    """Each estimate's compute."""
    passes_s: list[float]
    """``volume.max()`` over the same volume, just before."""
    stages_s: dict[str, list[float]]
    """Each stage's share (``PoseEstimate.timings_s``)."""
    n_points: int
    """The last estimate's cloud size."""


def _warm_series(scene: _PoseScene, estimator: PoseEstimator, *, runs: int) -> _Series:
    """``runs`` estimates after one warm-up (thread pools, first-touch memory), each from
    the last one's pose."""
    totals: list[float] = []
    passes: list[float] = []
    stages: dict[str, list[float]] = {}
    previous = None
    for i in range(runs + 1):
        volume = scene.rig.scanner.acquire()
        t0 = time.perf_counter()
        volume.data.max()
        numpy_pass = time.perf_counter() - t0
        t0 = time.perf_counter()
        est = estimator.estimate(
            volume, platform_plane_hint=scene.hint, previous_T_oct_sample=previous
        )
        total = time.perf_counter() - t0
        previous = est.T_oct_sample
        del volume
        if i == 0:
            continue  # warm-up (thread pools, first-touch memory)
        totals.append(total)
        passes.append(numpy_pass)
        for name, value in est.timings_s.items():
            stages.setdefault(name, []).append(value)
    return _Series(totals, passes, stages, est.quality.n_points)


def _cold_series(scene: _PoseScene, estimator: PoseEstimator, *, runs: int) -> list[float]:
    """``runs`` estimates with no previous pose (``pca+icp`` tries the PCA frame's flips)."""
    cold: list[float] = []
    for _ in range(runs):
        volume = scene.rig.scanner.acquire()
        cold.append(estimator.estimate(volume, platform_plane_hint=scene.hint).timings_s["total"])
        del volume
    return cold


def _pattern_compute(scene: _PoseScene, *, method: Method, runs: int) -> list[dict[str, Any]]:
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
            estimator = PoseEstimator(method=method, params=scene.params, reference=scene.reference)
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


def _step(rig: SimulatedRig, sign: float) -> None:
    rig.hexapod.move_relative(translation_mm=[0.2 * sign, 0.0, 0.0], rotation_deg=[0, 0, sign])
