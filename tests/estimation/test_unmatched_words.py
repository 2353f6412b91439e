"""An unmatched scan's words agree with its figures (an outside tester's cases: a box near
its reference, 100 % of its points on the reference's surface and 100 % seen again with ICP
fitness 0.00, was told "another sample, a mirror image …"; five fixed lines' remedy, "so that
the system removes it", ran on into the generic causes)."""

from __future__ import annotations

import numpy as np

from server.devices.presets import PRESETS
from server.estimation.artefacts import ArtefactReport
from server.estimation.quality import PoseQuality
from server.estimation.verify import scan_problem


def _unmatched(*, share: float, coverage: float, fitness: float) -> PoseQuality:
    return PoseQuality(
        n_points=2000,
        eigenvalues_mm2=np.array([0.3, 0.2, 0.01]),
        eigen_ratios=np.array([1.5, 20.0]),
        degenerate=False,
        touches_fov_border=False,
        icp_fitness=fitness,
        icp_rmse_mm=None,
        match_share=share,
        reference_coverage=coverage,
        matched=False,
    )


def _blob() -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.array([4.0, 4.5, 1.0]) + 0.3 * rng.standard_normal((2000, 3))


def test_a_cloud_on_the_reference_that_icp_failed_is_a_failed_fit() -> None:
    q = _unmatched(share=1.0, coverage=1.0, fitness=0.0)
    words = scan_problem(q, _blob(), grid=PRESETS["half"]) or ""
    assert "another sample" not in words and "mirror" not in words, words
    assert "registration" in words and "method PCA" in words


def test_a_cloud_off_the_reference_keeps_the_generic_causes() -> None:
    q = _unmatched(share=0.04, coverage=0.42, fitness=0.03)
    words = scan_problem(q, _blob(), grid=PRESETS["half"]) or ""
    assert "another sample" in words and "registration" not in words


def test_what_the_defences_found_is_its_own_sentence_after_the_causes() -> None:
    q = _unmatched(share=0.04, coverage=0.42, fitness=0.03)
    lines = ArtefactReport(lines=((0.4, 29.0), (0.8, 29.0)))
    words = scan_problem(q, _blob(), grid=PRESETS["half"], artefacts=lines) or ""
    assert "removes it:" not in words, words
    causes, found = words.index("another sample"), words.index("The scan also showed a fixed")
    assert causes < found and words.endswith("removes it.")
