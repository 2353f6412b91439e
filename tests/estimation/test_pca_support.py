"""The ``pca`` method's frames on the support both clouds share (``pca_support``): a session
that sees more of a sample's steep rim on one side, or a part the other did not see, moves
the full cloud's PCA frame; the frames of the shared part do not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.estimation.pca_support import SupportParams, shared_support_pose
from server.geometry.pca import pca_frame
from server.geometry.transforms import FloatArray, invert_T, make_T, pose_error

PITCH_MM = 0.04


def _cap(T_move: FloatArray, *, rim_mm: float, extra_side: bool, leg: bool) -> FloatArray:
    """An elliptic cap (3 x 1.6 mm, 0.5 mm high, tilted by 4° about x) moved by ``T_move``
    (a turn about z and a shift), seen on the scanner's 40 µm grid down to ``rim_mm`` above
    its base, or down to 0 on its +x side (``extra_side``: a session that sees the steep rim
    there); ``leg``: a thin flat part off its −y side that only this session sees."""
    g = np.arange(0.0, 8.0, PITCH_MM) + 0.5 * PITCH_MM
    X, Y = np.meshgrid(g, g, indexing="ij")
    inv = invert_T(T_move)
    u = inv[0, 0] * X + inv[0, 1] * Y + inv[0, 3] - 4.0  # the cap's own frame
    v = inv[1, 0] * X + inv[1, 1] * Y + inv[1, 3] - 4.0
    s = 1.0 - (u / 1.5) ** 2 - (v / 0.8) ** 2
    h = 0.5 * np.sqrt(np.clip(s, 0.0, None))
    z = 1.0 + h + math.tan(math.radians(4.0)) * v
    seen = (s > 0) & ((h > rim_mm) | (extra_side & (u > 0.5)))
    if leg:  # a leg 0.12 mm wide, 0.8 mm long, at the base's height
        seen_leg = (np.abs(u + 0.3) < 0.06) & (v < -0.8) & (v > -1.6)
        z = np.where(seen_leg, 1.0 + math.tan(math.radians(4.0)) * v + 0.02, z)
        seen |= seen_leg
    return np.c_[X[seen], Y[seen], z[seen]]


@pytest.mark.parametrize("moved", [False, True])
def test_the_shared_parts_frame_is_the_references(moved: bool) -> None:
    ref = _cap(np.eye(4), rim_mm=0.08, extra_side=False, leg=False)
    T_ref = pca_frame(ref).T_oct_sample
    c, s = math.cos(math.radians(6.0)), math.sin(math.radians(6.0))
    T_move = make_T(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), [0.3, -0.2, 0.0])
    T_move = T_move if moved else np.eye(4)
    cur = _cap(T_move, rim_mm=0.08, extra_side=True, leg=True)
    # The truth: the sample moved by T_move, so its frame is T_move · T_ref.
    truth = T_move @ T_ref
    full = pca_frame(cur, R_reference=truth[:3, :3], min_skewness=math.inf).T_oct_sample
    e_full = pose_error(full, truth)
    shared = shared_support_pose(ref, T_ref, cur, full, pitch_mm=PITCH_MM)
    e = pose_error(shared, truth)
    # The full frame is off by the rim and the leg: tens of µm and more than a degree.
    assert np.linalg.norm(e_full[:3]) > 0.03 and np.linalg.norm(e_full[3:]) > 1.0
    assert np.linalg.norm(e[3:]) < 0.25 * np.linalg.norm(e_full[3:])
    assert np.linalg.norm(e[:3]) < 0.5 * np.linalg.norm(e_full[:3])


def test_clouds_that_do_not_overlap_keep_the_full_frame() -> None:
    ref = _cap(np.eye(4), rim_mm=0.08, extra_side=False, leg=False)
    T_ref = pca_frame(ref).T_oct_sample
    cur = ref + np.array([0.0, 0.0, 0.1])
    far = make_T(np.eye(3), [3.0, 0.0, 0.0]) @ T_ref  # laid 3 mm off: nothing shared
    assert np.array_equal(shared_support_pose(ref, T_ref, cur, far, pitch_mm=PITCH_MM), far)


def test_the_trim_runs_until_its_kept_parts_stop_changing() -> None:
    """A put-back that lost a part (the cap's −x, −y quarter, as the degraded fly lost its
    abdomen's end): its full frame is turned 7.6° about the view. Each trim round lays the
    cloud by the last round's pose, so the part of the reference kept grows round by round
    (the degraded fly at the full preset: still 2.1° off after 3 rounds, 0.4° once they stop
    changing); a trim cut short ends where its next round would still move it."""
    ref = _cap(np.eye(4), rim_mm=0.08, extra_side=False, leg=False)
    T_ref = pca_frame(ref).T_oct_sample
    T_move = make_T(np.eye(3), [0.3, -0.2, 0.0])
    cur = _cap(T_move, rim_mm=0.08, extra_side=False, leg=False)
    u, v = cur[:, 0] - 4.3, cur[:, 1] - 3.8  # the cap's own frame
    cur = cur[~((u < -0.6) & (v < 0.0))]
    truth = T_move @ T_ref
    full = pca_frame(cur, R_reference=truth[:3, :3], min_skewness=math.inf).T_oct_sample
    trim_only = SupportParams(shared_rounds=0)
    once = shared_support_pose(ref, T_ref, cur, full, pitch_mm=PITCH_MM, params=trim_only)
    again = shared_support_pose(ref, T_ref, cur, once, pitch_mm=PITCH_MM, params=trim_only)
    assert np.linalg.norm(pose_error(again, once)[3:]) < 0.01  # its kept parts settled
    e_full, e = pose_error(full, truth)[5], pose_error(once, truth)[5]
    assert abs(e_full) > 5.0 and abs(e) < 0.5 * abs(e_full)


def test_the_distance_transform_is_scipys_to_the_bit() -> None:
    """``fast.edt`` against ``ndimage.distance_transform_edt``: random masks, closed ones (a
    footprint's), thin lines and a single empty cell."""
    from scipy import ndimage

    from server.estimation.fast.edt import distance_transform

    rng = np.random.default_rng(4)
    masks = [np.ones((9, 13), bool), np.ones((1, 40), bool), np.ones((40, 1), bool)]
    masks[0][4, 6] = masks[1][0, 39] = masks[2][0, 0] = False
    for k in range(200):
        nx, ny = rng.integers(1, 70, 2)
        m = rng.random((nx, ny)) < rng.uniform(0.3, 0.995)
        masks.append(ndimage.binary_closing(m) if k % 2 else m)
    for m in masks:
        if not m.all():
            assert np.array_equal(distance_transform(m), ndimage.distance_transform_edt(m))


def test_the_dilation_and_closing_are_scipys_to_the_bit() -> None:
    """``fast.morphology`` against ``ndimage``'s, by the cross: random masks of every density,
    one to three dilations, the caller's mask left as it was."""
    from scipy import ndimage

    from server.estimation.fast import morphology

    cross = ndimage.generate_binary_structure(2, 1)
    rng = np.random.default_rng(6)
    for _ in range(200):
        nx, ny = rng.integers(1, 50, 2)
        m = rng.random((nx, ny)) < rng.uniform(0.01, 0.99)
        before = m.copy()
        for k in (1, 2, 3):
            want = ndimage.binary_dilation(m, cross, iterations=k)
            assert np.array_equal(morphology.dilate(m, iterations=k), want)
        assert np.array_equal(morphology.close(m), ndimage.binary_closing(m, cross))
        assert np.array_equal(m, before)
