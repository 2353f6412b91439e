"""The pose pipeline at ``rig`` realism (issue 9, point 3): the surface depth read at the peak,
saturated wings kept from their clipped run, the static-sample estimate noise reported."""

from __future__ import annotations

import dataclasses

import numpy as np

from server.bench.pipeline import bench_static_noise
from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.estimation.segmentation import SegmentationParams, detect_surface, segment
from server.servo.loop import platform_plane_hint

POSE = [4.0, 4.5, 1.0, 5.0, -3.0, 10.0]  # the paper's first trial's: the fly's wings face up


def _fly_scan(realism: str) -> tuple[SimulatedRig, object]:
    rig = SimulatedRig(
        preset="quarter",
        sample="fly",
        seed=0,
        calibration_error=CalibrationError(1.0, 0.2),
        realism=realism,  # type: ignore[arg-type]
    )
    rig.place_sample_at_pose(POSE)
    return rig, rig.scanner.acquire()


def test_peak_depth_is_unbiased_and_keeps_the_saturated_wings() -> None:
    """At ``rig`` the fly's flat wings saturate; read off their clipped run they stay in the
    cloud (rejected, the cloud shrank to the body: 358 of 1388 points at the half preset),
    and the peak depth sits on the true surface where the crossing sits ~10 µm above it."""
    clouds = {}
    for realism in ("ideal", "rig"):
        rig, vol = _fly_scan(realism)
        hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
        for name, params in (
            # The quarter preset's depth grid is coarser than the peak's default limit: the
            # peak is read anyway here, where only its bias is judged.
            ("peak", SegmentationParams(peak_max_voxel_um=20.0)),
            ("reject", SegmentationParams(peak_max_voxel_um=20.0, clipped_depth=False)),
            ("crossing", SegmentationParams(surface_depth="crossing")),
        ):
            surf = detect_surface(vol.data, vol.voxel_size_um, params=params)  # type: ignore[attr-defined]
            seg = segment(surf, params=params, platform_plane_hint=hint)
            true_depth = rig.scanner._last_hits.depth_mm  # the simulator's truth
            err_um = (surf.depth_mm - true_depth)[seg.mask] * 1000.0
            clouds[realism, name] = (seg.n_points, float(np.median(err_um)))
    n_ideal = clouds["ideal", "peak"][0]
    assert clouds["rig", "peak"][0] >= 0.75 * n_ideal, clouds
    assert clouds["rig", "reject"][0] <= 0.6 * n_ideal, clouds  # the wings are that much
    for realism in ("ideal", "rig"):
        assert abs(clouds[realism, "peak"][1]) < 1.0, clouds
        assert clouds[realism, "crossing"][1] < -3.0, clouds  # in the PSF's rise


def test_static_sample_estimate_noise_at_rig() -> None:
    """Std over 20 volumes of a static fly at ``rig`` realism (quarter preset), both methods.
    Measured 2026-12-16 with the peak depth: pca+icp t 0.66 / 0.38 / 0.21 µm, θu 0.007 /
    0.007 / 0.023°; the quarter preset now reads the crossing (``peak_max_voxel_um``), t
    0.74 / 0.58 / 0.19 µm, θu 0.010 / 0.011 / 0.058°; pca t 28 / 5.8 / 1.4 µm, θu 0.09 /
    0.27 / 2.0° (its frame follows what the speckle shows)."""
    out = bench_static_noise(preset="quarter", sample="fly", volumes=20, realism="rig")
    print(out)  # the figures themselves, for the record (pytest -s)
    assert out["realism"] == "rig"
    icp = out["pca+icp"]
    assert icp["n"] == 20 and icp["failed"] == 0
    assert max(icp["t_std_um"]) < 2.0, icp
    assert max(icp["theta_u_std_deg"]) < 0.15, icp
    # ICP onto the reference is the better estimate by far, in every axis.
    pca = out["pca"]
    assert np.all(np.array(pca["theta_u_std_deg"]) > np.array(icp["theta_u_std_deg"]))


def test_segmentation_params_round_trip_with_the_new_fields() -> None:
    p = dataclasses.replace(SegmentationParams(), surface_depth="crossing", clipped_depth=False)
    assert SegmentationParams.from_dict(p.to_dict()) == p
