"""The same clouds registered again give the same pose, to the last bit: Open3D's TBB sums
its points' terms in an order that changes from call to call, and over ICP's iterations
the ends drifted micrometres apart, so that two runs of one trial with the compute charge
fixed took different paths and verdicts (issue 24: a standing core matched in one run and
matched nothing in the next). On one core the order is fixed either way: this test can only
fail where Open3D has more than one thread (the CI's and this project's machines do)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from kits import synth  # tests/kits/synth.py (pytest puts tests/ on the path)

from server.estimation.icp import ReferenceModel, register
from server.estimation.icp_pose import refine_pose


def _moved_blob(seed: int) -> tuple[ReferenceModel, np.ndarray, np.ndarray]:
    """A blob reference, the blob moved 2° / 0.2 mm with depth noise, and the start."""
    ref = ReferenceModel(synth.blob_cloud())
    rng = np.random.default_rng(seed)
    T_ref = ref.T_oct_sample
    D = synth.random_motion(rng, max_deg=2.0, max_mm=0.2, about=T_ref[:3, 3])
    cur = synth.blob_cloud(D)
    cur[:, 2] += rng.normal(0.0, 0.0015, len(cur))
    return ref, cur, T_ref


@pytest.mark.skipif(o3d.utility.get_max_threads() < 2, reason="one thread is repeatable anyway")
@pytest.mark.parametrize("seed", [0, 1])
def test_the_same_clouds_give_the_same_pose_every_time(seed: int) -> None:
    ref, cur, T_ref = _moved_blob(seed)
    poses = {
        refine_pose(ref, cur.copy(), T_pca=T_ref, T_previous=T_ref)[0].tobytes() for _ in range(8)
    }
    assert len(poses) == 1, f"{len(poses)} different poses from 8 registrations of one cloud"
    starts = {
        register(ref, cur.copy(), T_init=np.eye(4), scales="coarse").T_ref_cur.tobytes()
        for _ in range(8)
    }
    assert len(starts) == 1, f"{len(starts)} different coarse ends from one start"


def test_open3d_keeps_every_core_between_registrations() -> None:
    """The limit holds within a registration only: the simulator's ray casting and whatever
    else runs on Open3D keep their threads."""
    before = o3d.utility.get_max_threads()
    ref, cur, T_ref = _moved_blob(2)
    refine_pose(ref, cur, T_pca=T_ref, T_previous=T_ref)
    assert o3d.utility.get_max_threads() == before
