"""``pca``'s translation error that repeats at every pose of a job (issue 23, point 2): the
centroid's shift from the rim one scanner session sees and the other not, measured at the
job's end by registering its cloud onto the reference's.

A PCA pose's translation is its cloud's centroid. The cloud's outline ends where the sample's
dim rim falls under the detection threshold, which is set by the session's brightness and
noise floor (each within ±6 dB at ``rig``), not by the pose: a follow-up session 15 dB
brighter than the reference's (the fly of paper test 7: −10.6 dB against +4.0 dB signal over
floor) sees 100-160 more A-scans along its outline at the half preset's 40 µm pitch, most at
one end, and its centroid lies 40-70 µm off along the long axis at every pose of the job;
the same sessions at the full preset's 20 µm, 11-22 µm. No scatter shows it and no
reference cloud alone tells it (the rim that flips is the one near the threshold: a whole
outline ring taken off moves the ant's centroid 150 µm where its sessions' differ by 8-12,
the fly's 47 where they differ by 70). A registration sees it: ICP of the end's cloud onto
the reference's matches the material both sessions saw, and its pose differs from the PCA
pose by the centroid's error (measured on the paper trials at half, at and ±60 µm, ±0.5°
about their reference pose: |pca − icp| within 0-4 µm of |pca − truth|, in 10-60 ms).
``trace_bound.records_bound`` takes it, plus the registration's own error, where it exceeds
``trace_bound.UNSEEN_BIAS``'s prior for it.
"""

from __future__ import annotations

import numpy as np

from server.estimation.estimator import PoseEstimate
from server.estimation.icp import ReferenceModel
from server.estimation.icp_pose import refine_pose

__all__ = ["RIM_MIN_FITNESS", "rim_error_mm"]

#: A registration that matched under this share of the end's points says nothing of the rim
#: (another sample, a cut, a cover): the bound keeps ``trace_bound.UNSEEN_BIAS``'s prior alone.
RIM_MIN_FITNESS = 0.5


def rim_error_mm(reference: ReferenceModel, estimate: PoseEstimate) -> float | None:
    """How far (mm) the ``pca`` pose ``estimate`` puts the sample from where ICP of its cloud
    onto ``reference`` puts it, started from that pose: the centroid's error from what one
    session saw and the other not (see the module). None where the cloud is too small or the
    registration matched too little to say."""
    points = np.asarray(estimate.points_mm, dtype=np.float64)
    if points.ndim != 2 or len(points) < 4:
        return None
    T_pca = np.asarray(estimate.T_oct_sample, dtype=np.float64)
    if not np.all(np.isfinite(T_pca)):
        return None
    try:
        T_icp, res = refine_pose(reference, points, T_pca=T_pca, T_previous=T_pca)
    except (np.linalg.LinAlgError, ValueError):  # a cloud with no frame (a plane, a line)
        return None
    if not res.fitness >= RIM_MIN_FITNESS or not np.all(np.isfinite(T_icp)):
        return None
    return float(np.linalg.norm(T_icp[:3, 3] - T_pca[:3, 3]))
