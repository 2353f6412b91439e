"""``pca``'s translation error from the rim its two scanner sessions see differently
(``servo.pca_rim``, issue 23): the paper's fly of test 7 at the half preset ended 74-77 µm off
in translation within a bound of ±63-67 µm, its 45 µm prior for that rim short of what the
reference's dim session (−10.6 dB signal over floor) against the follow-up's (+4.0 dB) moved
its centroid. A registration of the end's cloud onto the reference's reads that error, and
the bound carries it where it exceeds the prior."""

from __future__ import annotations

import numpy as np
import pytest
from kits.records_kit import still_record

from server.bench.demo import trial_rig
from server.bench.trials import load_trials
from server.geometry.transforms import pose_error
from server.servo.loop import platform_plane_hint
from server.servo.pca_rim import rim_error_mm
from server.servo.records import IterationRecord
from server.servo.trace_bound import UNSEEN_BIAS, records_bound


def _at_reference(test: int) -> tuple[float, float | None]:
    """Paper trial ``test`` (``rig``, half) put back exactly at its reference pose in the
    follow-up session: ``pca``'s true translation error (mm) and what the rim term reads."""
    trial = next(t for t in load_trials() if t.test == test)
    setup = trial_rig(trial, preset="half", realism="rig", method="pca")
    rig, ref = setup.rig, setup.reference
    rig.place_sample_at_pose(trial.reference())
    hint = platform_plane_hint(rig.calibration, rig.hexapod.T_base_platform())
    est = ref.estimator.estimate(rig.scanner.acquire(), platform_plane_hint=hint)
    said = pose_error(ref.T_oct_sample, est.T_oct_sample)
    truth = pose_error(setup.T_ref_true, rig.true_T_oct_sample())
    model = ref.estimator.reference
    assert model is not None
    return float(np.linalg.norm(said[:3] - truth[:3])), rim_error_mm(model, est)


@pytest.mark.parametrize("test", [7, 9], ids=["fly-7", "ant-9"])
def test_a_registration_reads_pcas_rim_error(test: int) -> None:
    """The fly of test 7 reads 70 µm off at its reference pose (beyond the 45 µm prior), the
    ant of test 9 13 µm: the term within 5 µm of each."""
    off_mm, rim_mm = _at_reference(test)
    assert rim_mm is not None
    assert abs(rim_mm - off_mm) < 0.005, (off_mm, rim_mm)
    if test == 7:
        assert off_mm > UNSEEN_BIAS["pca"][0] + 0.01, off_mm


def _records(n: int) -> list[IterationRecord]:
    rng = np.random.default_rng(4)
    return [
        still_record(i, np.concatenate([0.002 * rng.normal(size=3), 0.02 * rng.normal(size=3)]))
        for i in range(n)
    ]


@pytest.mark.parametrize(
    ("method", "rim_mm", "wider_mm"),
    [
        ("pca", 0.075, 0.075 + UNSEEN_BIAS["pca+icp"][0] - UNSEEN_BIAS["pca"][0]),
        ("pca", 0.02, 0.0),
        ("pca+icp", 0.075, 0.0),
    ],
    ids=["pca-beyond-prior", "pca-within-prior", "pca+icp-untouched"],
)
def test_the_bound_carries_a_rim_beyond_its_prior(
    method: str, rim_mm: float, wider_mm: float
) -> None:
    """A rim read beyond the prior takes its place (plus the registration's own error); one
    within it, or any for ``pca+icp``, leaves the bound as it was."""
    kwargs = {"dt_s": 0.1, "own_pattern": "half", "method": method, "pitch_um": 40.0}
    off = records_bound(_records(4), **kwargs)
    on = records_bound(_records(4), rim_mm=rim_mm, **kwargs)
    assert off is not None and on is not None
    assert on.bound_t_mm - off.bound_t_mm == pytest.approx(wider_mm, abs=1e-9)
    assert on.bound_r_deg == off.bound_r_deg
