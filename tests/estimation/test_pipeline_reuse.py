"""Work the pose pipeline no longer repeats (issue 27), against the plain form it replaced:
the verify check's steepness asked only of the points with no reference near (none, once an
estimate matches), the same cloud's normals not computed twice (ICP's source, then verify),
and glibc's heap kept for the next estimate's temporaries (the same estimates)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from kits import synth  # tests/kits/synth.py (pytest puts tests/ on the path)

from server.estimation import heap, icp_normals, verify
from server.estimation.icp import NORMAL_MAX_NN, ReferenceModel

pytestmark = pytest.mark.skipif(not icp_normals.available, reason="the grid path needs numba")

_ROOT = Path(__file__).resolve().parents[2]


def _height_map(seed: int, *, pitch_mm: float = 0.02) -> npt.NDArray[np.float64]:
    """A rough height map with holes and a cliff on a regular grid (row-major, as segmented)."""
    rng = np.random.default_rng(seed)
    x = 1.3 + pitch_mm * np.arange(70)
    y = -0.7 + pitch_mm * np.arange(50)
    X, Y = np.meshgrid(x, y, indexing="ij")
    Z = 0.5 * np.sin(3.0 * X) * np.cos(2.0 * Y) + 0.08 * (x[35] < X)
    Z += rng.normal(0.0, 0.002, Z.shape)
    keep = rng.random(Z.shape) > 0.15
    return np.column_stack([X[keep], Y[keep], Z[keep]])


def _fresh() -> None:
    icp_normals._last = None  # no answer kept from another test


def test_the_normals_at_some_points_are_the_whole_answers_there() -> None:
    _fresh()
    P = _height_map(0)
    at = np.random.default_rng(1).choice(len(P), size=300, replace=False)
    part = icp_normals.incidence_cos(P, radius_mm=0.15, max_nn=30, at=at)
    _fresh()
    whole = icp_normals.incidence_cos(P, radius_mm=0.15, max_nn=30)
    assert part is not None and whole is not None
    assert np.array_equal(part, whole[at])  # the same neighbours, the same arithmetic
    one = icp_normals.incidence_cos(P + 0.0, radius_mm=0.15, max_nn=30, at=at, workers=1)
    assert one is not None and np.array_equal(one, whole[at])  # kept answer: the same


def test_the_same_cloud_asked_again_is_not_computed_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _fresh()
    calls: list[int] = []
    computed = icp_normals._incidence_cos

    def counting(P: npt.NDArray[np.float64], **kw: object) -> object:
        calls.append(len(P))
        return computed(P, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(icp_normals, "_incidence_cos", counting)
    P = _height_map(2)
    first = icp_normals.incidence_cos(P, radius_mm=0.15, max_nn=30)
    assert first is not None
    first[:] = -1.0  # the caller's copy: the kept answer is not touched
    again = icp_normals.incidence_cos(P.copy(), radius_mm=0.15, max_nn=30)
    assert again is not None and len(calls) == 1
    _fresh()
    assert np.array_equal(again, computed(P, radius_mm=0.15, max_nn=30, workers=None, at=None))
    moved = P.copy()
    moved[7, 2] += 1e-9  # another cloud, however close: computed
    icp_normals.incidence_cos(moved, radius_mm=0.15, max_nn=30)
    icp_normals.incidence_cos(moved, radius_mm=0.10, max_nn=30)  # another radius: computed
    assert len(calls) == 3


def _plain_counted(
    reference: ReferenceModel, P: npt.NDArray[np.float64], near: npt.NDArray[np.bool_]
) -> int:
    """The count as it was: every point's steepness, then those with no reference near."""
    p = reference.params
    cos_z = icp_normals.incidence_cos(P, radius_mm=p.normal_radius_mm, max_nn=NORMAL_MAX_NN)
    if cos_z is None:
        return len(P)
    steep = cos_z < math.cos(math.radians(p.max_incidence_deg))
    unseen = int(np.count_nonzero(~near & steep))
    return len(P) - unseen if unseen <= verify.MAX_UNSEEN_STEEP * len(P) else len(P)


def test_the_match_share_counts_as_before_and_asks_no_normal_where_all_match(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    reference = ReferenceModel(synth.blob_cloud())
    P = _height_map(3)
    rng = np.random.default_rng(4)
    for share_far in (0.05, 0.2, 0.5):  # a few far, a minority, too many to leave out
        near = rng.random(len(P)) >= share_far
        _fresh()
        assert verify._counted(reference, P, near) == _plain_counted(reference, P, near)
    asked: list[int] = []
    monkeypatch.setattr(icp_normals, "_incidence_cos", lambda P, **kw: asked.append(1))
    monkeypatch.setattr(icp_normals, "_last", None)
    assert verify._counted(reference, P, np.ones(len(P), np.bool_)) == len(P)
    assert asked == []  # the code before computed every point's normal here


def test_the_heap_is_pinned_once_on_glibc() -> None:
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's mallopt")
    assert heap.keep_freed_memory() is True
    assert heap.keep_freed_memory() is True  # once: the same answer


_SERIES = """
import json, sys
from server.estimation import heap
if sys.argv[1] == "off":
    heap._applied = False  # never pinned in this process
from server.bench.pipeline import _PoseScene
from server.estimation.estimator import PoseEstimator
out = []
for method in ("pca+icp", "pca"):
    scene = _PoseScene.make(preset="half", sample="fly", seed=0, realism="rig")
    est = PoseEstimator(method=method, params=scene.params, reference=scene.reference)
    prev = None
    for _ in range(3):
        e = est.estimate(scene.rig.scanner.acquire(), platform_plane_hint=scene.hint,
                         previous_T_oct_sample=prev)
        prev = e.T_oct_sample
        q = e.quality
        std = [] if q.pose_std is None else q.pose_std.tolist()
        out.append([*e.T_oct_sample.ravel().tolist(), len(e.points_mm),
                    *e.points_mm.sum(axis=0).tolist(), *std, q.match_share,
                    q.reference_coverage, q.icp_fitness or 0.0])
print(json.dumps(out))
"""


@pytest.mark.slow
def test_the_pinned_heap_gives_the_same_estimates() -> None:
    """Memory reused (not fresh zeroed pages) changes nothing an estimate reads: two
    processes, the heap pinned and not, give the same poses, clouds and match figures, to
    the last digits that two runs of one code differ by (Open3D's threads sum in their own
    order: 1e-15 apart, measured)."""
    runs = {}
    for mode in ("on", "off"):
        done = subprocess.run(
            [sys.executable, "-c", _SERIES, mode],
            cwd=_ROOT,
            capture_output=True,
            text=True,
            timeout=600,
            check=True,
        )
        runs[mode] = json.loads(done.stdout.strip().splitlines()[-1])
    assert len(runs["on"]) == len(runs["off"]) == 6
    for on, off in zip(runs["on"], runs["off"], strict=True):
        assert len(on) == len(off)
        assert np.allclose(on, off, rtol=1e-9, atol=1e-12)
