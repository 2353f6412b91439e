"""``pca``'s shared support (``pca_support``, issue 27) against its plain oracle
(``tests/kits/support_plain``, the code before): the reference's half prepared once and kept
by the estimator, the grid's work cropped to the current cloud's footprint, the frames without
``pca_frame``'s third moments. The same poses to the bit, on the simulator's clouds of a fly
and an ant and on a synthetic cap, laid by estimates from on the spot to well off the grid
(the crop then meets the grid's edge, or nothing is shared). The cells by numba's kernels
(``fast.support``) or by numpy, alike."""

from __future__ import annotations

import math

import numpy as np
import pytest
from kits.support_plain import shared_support_pose as plain_pose

from server.devices.sim.rig import SimulatedRig
from server.estimation import pca_support
from server.estimation.pca_support import SharedSupport, SupportReference, shared_support_pose
from server.estimation.pipeline import segment_volume
from server.estimation.segmentation import SegmentationParams
from server.geometry.pca import pca_frame
from server.geometry.transforms import FloatArray, make_T, rotation_from_theta_u
from server.servo.observe import acquire

PITCH_MM = 0.04  # the half preset's


def _clouds(sample: str) -> tuple[FloatArray, FloatArray]:
    """The simulator's segmented clouds (half preset, ``rig``) of ``sample`` at the paper's
    first trial's pose and put back 0.1 mm and 1.5° away."""
    rig = SimulatedRig(preset="half", sample=sample, seed=11, realism="rig")
    clouds = []
    for pose in ([4.0, 4.5, 1.0, 5.0, -3.0, 10.0], [4.1, 4.5, 1.0, 5.0, -3.0, 11.5]):
        rig.place_sample_at_pose(pose)
        scan = acquire(
            scanner=rig.scanner, hexapod=rig.hexapod, T_oct_base_estimate=rig.calibration
        )
        seg, *_ = segment_volume(scan.volume, SegmentationParams(), scan.hint)
        clouds.append(seg.points_mm)
    return clouds[0], clouds[1]


def _starts(T: FloatArray, n: int) -> list[FloatArray]:
    """``T`` and ``n`` estimates about it: turned up to ~10°, shifted up to ~2 mm."""
    rng = np.random.default_rng(1)
    out = [T]
    for k in range(n):
        turn = rotation_from_theta_u(rng.normal(0.0, math.radians(2.0) * (k % 5), 3))
        out.append(make_T(turn, rng.normal(0.0, 0.4 * (k % 6), 3)) @ T)
    return out


@pytest.mark.parametrize(("sample", "kernels"), [("fly", True), ("ant", True), ("fly", False)])
def test_the_shared_support_gives_the_plain_poses(
    sample: str, kernels: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Both ways: the grid's cells by the numba kernels (``fast.support``), and by numpy."""
    monkeypatch.setattr(pca_support.support_fast, "available", kernels)
    ref, cur = _clouds(sample)
    T_ref = pca_frame(ref).T_oct_sample
    T_cur = pca_frame(cur, R_reference=T_ref[:3, :3], min_skewness=math.inf).T_oct_sample
    prepared = SupportReference.prepare(ref, pitch_mm=PITCH_MM, params=pca_support.SupportParams())
    kept = SharedSupport()
    moved = 0
    for T0 in _starts(T_cur, 40):
        want = plain_pose(ref, T_ref, cur, T0, pitch_mm=PITCH_MM)
        moved += not np.array_equal(want, T0)
        assert np.array_equal(shared_support_pose(ref, T_ref, cur, T0, pitch_mm=PITCH_MM), want)
        got = shared_support_pose(ref, T_ref, cur, T0, pitch_mm=PITCH_MM, prepared=prepared)
        assert np.array_equal(got, want)
        assert np.array_equal(kept.pose(ref, T_ref, cur, T0, pitch_mm=PITCH_MM), want)
    assert 10 <= moved <= 40  # both: starts that share a support, and starts that do not


def test_a_cloud_laid_over_the_grids_edge() -> None:
    """Laid 1.0-1.6 mm off the reference (the grid reaches 1 mm beyond it): the crop meets
    the grid's edge and part of the cloud falls off the grid."""
    ref, cur = _clouds("fly")
    T_ref = pca_frame(ref).T_oct_sample
    for dx in (1.0, 1.2, 1.6, -1.3):
        for axis in (0, 1):
            shift = np.zeros(3)
            shift[axis] = dx
            T0 = make_T(np.eye(3), shift) @ T_ref
            want = plain_pose(ref, T_ref, cur + shift, T0, pitch_mm=PITCH_MM)
            got = shared_support_pose(ref, T_ref, cur + shift, T0, pitch_mm=PITCH_MM)
            assert np.array_equal(got, want)


def test_the_reference_is_prepared_once_per_grid(monkeypatch: pytest.MonkeyPatch) -> None:
    ref, cur = _clouds("fly")
    T_ref = pca_frame(ref).T_oct_sample
    calls: list[float] = []
    original = SupportReference.prepare.__func__  # type: ignore[attr-defined]

    def counted(cls: type[SupportReference], points_mm: FloatArray, **kw: object) -> object:
        calls.append(float(kw["pitch_mm"]))  # type: ignore[arg-type]
        return original(cls, points_mm, **kw)

    monkeypatch.setattr(SupportReference, "prepare", classmethod(counted))
    kept = SharedSupport()
    for pitch in (PITCH_MM, PITCH_MM, 2 * PITCH_MM, PITCH_MM, 2 * PITCH_MM):
        want = plain_pose(ref, T_ref, cur, T_ref, pitch_mm=pitch)
        assert np.array_equal(kept.pose(ref, T_ref, cur, T_ref, pitch_mm=pitch), want)
    assert calls == [PITCH_MM, 2 * PITCH_MM]
    # Another reference cloud is prepared anew, not taken for the kept one.
    other = ref[::2].copy()
    want = plain_pose(other, T_ref, cur, T_ref, pitch_mm=PITCH_MM)
    assert np.array_equal(kept.pose(other, T_ref, cur, T_ref, pitch_mm=PITCH_MM), want)
    assert calls == [PITCH_MM, 2 * PITCH_MM, PITCH_MM]
