"""One truth per number (issue 12, point 1): an iteration's ``n_points`` is the same
quantity as a biopsy's — the surface points kept from its C-scan, the cloud a biopsy would
store — and the PCA's share of them is ``n_pca_points``, as a biopsy's
``quality.n_pca_points``. Here on the loop's record, with an estimator whose two counts
differ; the API's trace, events and CSV are in ``test_console_api``."""

from __future__ import annotations

import dataclasses

import numpy as np
from kits.kinematic import TRIALS, KinematicRig, make_loop

from server.estimation.estimator import PoseEstimate

KEPT, PCA = 600, 480


class DetailedRig(KinematicRig):
    """The truth-reading estimator, its cloud ``KEPT`` points of which the PCA used ``PCA``."""

    def estimate(self, volume, **kw) -> PoseEstimate:  # type: ignore[no-untyped-def]
        est = super().estimate(volume, **kw)
        return dataclasses.replace(
            est,
            points_mm=np.zeros((KEPT, 3)),
            quality=dataclasses.replace(est.quality, n_points=PCA),
        )


def test_an_iterations_n_points_counts_the_kept_cloud_and_n_pca_points_the_pca() -> None:
    trial = TRIALS[2]
    result = make_loop(DetailedRig(trial["initial_pose"]), trial["reference_pose"]).run()
    assert result.records
    assert {(r.n_points, r.n_pca_points) for r in result.records} == {(KEPT, PCA)}
