"""Closed loop on the simulated rig through the real imaging pipeline, and `octservo demo`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from server.bench.demo import Trial, load_trials, run_demo, run_trial, trial_rig
from server.cli import main
from server.data import changed_trials
from server.devices.sim.rig import CalibrationError

TRIALS = {t.test: t for t in load_trials()}


def test_closed_loop_converges_from_a_table2_initial_error() -> None:
    """Test 3 (the branch, the paper's largest translation error), quarter preset, 1° / 0.2 mm
    hand-eye error, hexapod repeatability on: converges, and lands on the true pose."""
    r = run_trial(TRIALS[3], method="pca+icp", preset="quarter")
    assert r.state == "converged", r.reason
    assert r.iterations <= 60
    np.testing.assert_allclose(r.initial_error[:3], TRIALS[3].initial_error[:3], atol=0.05)
    t_err, r_err = np.abs(r.final_true_error[:3]), np.abs(r.final_true_error[3:])
    assert t_err.mean() < 0.005 and r_err.mean() < 0.05, r.final_true_error


def test_the_papers_method_earns_no_verdict_its_data_does_not() -> None:
    """On the quarter preset the paper's PCA estimate of the branch's rotation scatters by
    tenths of a degree, near its default tolerance (0.3°). Whatever the run ends with, no
    verdict the truth does not earn: converged only within 3x the tolerance of the truth (it
    used to call cancelling signed errors converged, 87 µm / 3.2° off), else failed with the
    remedy, or settled within a 95 % bound that holds, naming the better method."""
    r = run_trial(TRIALS[3], method="pca", preset="quarter")
    if r.state == "converged":
        assert not r.false_converged, (r.final_true_error, r.reason)
    elif r.state == "settled":
        assert r.bound_holds, (r.final_true_error, r.bound95_t_um, r.bound95_r_deg)
        assert "pca+icp would" in r.reason
    else:
        assert r.state == "failed" and "too noisy" in r.reason and "pca+icp" in r.reason


def test_trials_file_may_name_a_mesh_and_a_changed_sample(tmp_path) -> None:
    """A lab's own trial: a mesh file (mm) as the sample, no reference_pose (from the error)."""
    import open3d as o3d

    from server.devices.sim.samples import procedural_sample

    mesh_path = tmp_path / "stem.ply"
    o3d.io.write_triangle_mesh(str(mesh_path), procedural_sample("branch").mesh)
    doc = {
        "trials": [
            {
                "test": 1,
                "sample": "stem.ply",
                "lambda_t": 3,
                "lambda_r": 0.52,
                "initial_pose": [4.0, 4.5, 1.0, 2.0, 0.0, 5.0],
                "initial_error": [0.4, -0.3, 0.1, 0.0, 0.0, -4.0],
            }
        ]
    }
    path = tmp_path / "trials.json"
    path.write_text(json.dumps(doc))
    out = tmp_path / "out.json"
    # The quarter preset's ICP scatters the branch's rotation by ~0.04°: a 0.05° tolerance.
    args = ["--preset", "quarter", "--realism", "ideal", "--tol-r-deg", "0.05", "--json", str(out)]
    code = main(["demo", "--trials-file", str(path), *args])
    result = json.loads(out.read_text())
    assert code == 0, result
    (trial,) = result["trials"]
    assert trial["sample"] == "stem.ply" and trial["converged"]
    assert set(result["summary"]) >= {
        "true_t_mean_mm",
        "true_t_std_mm",
        "true_r_mean_deg",
        "true_r_std_deg",
        "feature_t_mean_mm",
        "feature_r_mean_deg",
        "converged",
    }
    assert len(trial["final_true_error"]) == 6 and all(map(math.isfinite, trial["initial_error"]))


def test_bad_trials_file_is_a_clear_error(tmp_path, capsys) -> None:
    path = tmp_path / "bad.json"
    path.write_text('{"trials": [{"test": 1, "sample": "fly", "lambda_t": -3}]}')
    assert main(["demo", "--trials-file", str(path)]) == 2
    err = capsys.readouterr().err
    assert "not a valid trials file" in err and "lambda_t" in err
    assert main(["demo", "--trials", "42", "--preset", "quarter"]) == 2
    assert "no trial [42]" in capsys.readouterr().err


def test_reference_pose_defaults_to_initial_pose_plus_error() -> None:
    t = Trial(
        test=1,
        sample="fly",
        lambda_t=1,
        lambda_r=1,
        initial_pose=[1, 2, 3, 4, 5, 6],
        initial_error=[0.5, 0, 0, 0, 0, -1],
    )
    assert t.reference() == (1.5, 2, 3, 4, 5, 5)
    assert TRIALS[10].samples() == ("fly", "degraded-fly")


def test_a_trial_puts_the_sample_back_in_another_session_than_its_reference() -> None:
    """The reference is one day's scan, the repositioning another's: at ``rig`` the follow-up's
    scanner has its own brightness and noise floor."""
    setup = trial_rig(TRIALS[4], preset="quarter", realism="rig", seed=0)
    reference, follow_up = setup.reference_session, setup.rig.scanner.session
    assert reference is not None and follow_up is not None
    assert reference != follow_up
    assert setup.rig.scanner.acquire().metadata["seed"] != 4000  # not the reference's


def test_bench_sim_writes_json(tmp_path) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "sim", "--preset", "quarter", "--runs", "2", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["preset"] == "quarter" and doc["shape"] == [100, 113, 256] and doc["runs"] == 2
    assert doc["median_s"] > 0


@pytest.mark.slow
def test_full_demo_gives_only_earned_verdicts() -> None:
    """All ten trials of TABLE II at the half preset, both methods (docs/results.md's figures):
    pca+icp converges wherever its estimate's noise allows (all but the ant's two trials,
    whose roll scatters above 0.02°: those settle with a bound the truth is within, or fail
    in words) and never beyond 3x its tolerance of the truth; every
    trial of both methods lands within the paper's real-rig translation accuracy."""
    doc = run_demo(
        trials=list(TRIALS.values()),
        methods=["pca+icp", "pca"],
        preset="half",
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
    )
    ours, paper = doc["methods"]["pca+icp"]["summary"], doc["methods"]["pca"]["summary"]
    table = doc["methods"]["pca+icp"]["table"]
    assert ours["false_converged"] == 0, table
    assert ours["converged_within_3x_tolerance"] >= 8, table
    # The paper's gains take 20-47 iterations on its rig; the ant of test 8 needs up to 69 to
    # earn its verdict (AMD EPYC: Open3D's ray casting rounds otherwise than on Intel, and
    # the same code's volumes, and with them the ant's path, differ; 60 on the Xeon).
    assert ours["max_iterations"] <= 80
    assert ours["true_t_mean_mm"] <= 0.005 and ours["true_r_mean_deg"] <= 0.05
    for t in doc["methods"]["pca+icp"]["trials"]:
        if t["state"] == "settled":  # at the estimate's floor: how close, and truly so
            assert "back within" in t["reason"] and t["bound_holds"], t
        elif not t["converged"]:  # failed in words, never at max_iterations in silence
            # The ant's estimate either scatters ("too noisy") or, with the surface read at
            # its peak, alternates between two solutions a few µm apart ("oscillates ... the
            # pose estimate alternates"): both are the estimate's limit, said with a remedy.
            assert "too noisy" in t["reason"] or "alternates" in t["reason"], t["reason"]
            assert "not converged after" not in t["reason"]
    assert paper["true_t_mean_mm"] <= 0.052, doc["methods"]["pca"]["table"]
    shown = doc["methods"]["pca"]["table"]
    assert shown.count("FALSE") == paper["false_converged"]  # each one is marked


CHANGED = {t.test: t for t in load_trials(builtin="changed")}


def test_changed_mesh_file_trial_reports_the_physical_true_error(tmp_path, monkeypatch) -> None:
    """A trial whose sample put back is a mesh file with 20 % cut away, in the reference
    file's coordinates: the demo's true error is the rigid motion of the file's material
    coordinates (computed here from the file frames alone), not the offset of the cut mesh's
    own PCA frame (0.33 mm / 7.4° for this cut; the demo reported 95 µm for 0.4 µm before)."""
    import open3d as o3d

    import server.bench.trial_rig as rig_module
    from server.devices.sim.changes import apply_changes
    from server.devices.sim.samples import procedural_sample
    from server.geometry.transforms import pose_error

    fly = procedural_sample("fly")
    cut = apply_changes(fly, [{"cut": {"fraction": 0.2, "side": "-x"}}])
    assert o3d.io.write_triangle_mesh(str(tmp_path / "fly.ply"), fly.mesh)
    assert o3d.io.write_triangle_mesh(str(tmp_path / "fly-cut.ply"), cut.mesh)
    placed: list = []  # (rig, T_oct_file) at each placement: file coordinates -> oct

    class Recording(rig_module.SimulatedRig):
        def place_sample(self, **kwargs):  # type: ignore[no-untyped-def]
            T = super().place_sample(**kwargs)
            T_oct_mesh = self.true_T_oct_platform() @ self.T_platform_mesh
            placed.append((self, T_oct_mesh @ self.sample.T_mesh_file))
            return T

    monkeypatch.setattr(rig_module, "SimulatedRig", Recording)
    trial = Trial.model_validate(
        TRIALS[4].model_dump() | {"sample": "fly.ply", "repositioned_sample": "fly-cut.ply"}
    )
    r = run_trial(trial, method="pca+icp", preset="quarter", base_dir=tmp_path, max_iterations=60)
    (_, T_oct_file_ref), (rig, _) = placed[-2], placed[-1]
    # Any frame fixed in the (shared) file coordinates: its motion is the physical error.
    T_file_frame = np.linalg.inv(rig.sample.T_mesh_file) @ rig.sample.T_mesh_sample
    T_oct_file_end = rig.true_T_oct_platform() @ rig.T_platform_mesh @ rig.sample.T_mesh_file
    physical = pose_error(T_oct_file_ref @ T_file_frame, T_oct_file_end @ T_file_frame)
    np.testing.assert_allclose(r.final_true_error, physical, atol=1e-9)
    assert r.repositioned_sample == "fly-cut.ply"
    assert np.linalg.norm(r.final_true_error[:3]) < 0.01, r  # the servo ended near the truth


def test_trial_change_is_validated_with_a_clear_error(tmp_path, capsys) -> None:
    t = Trial.model_validate(
        TRIALS[4].model_dump() | {"change": {"cut": {"fraction": 0.2, "side": "+x"}}}
    )
    assert t.change is not None and t.change[0].kind == "cut"  # one change alone is a list
    doc = {"trials": [TRIALS[4].model_dump() | {"change": [{"shrink": {"pct": 3, "x": 1}}]}]}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    assert main(["demo", "--trials-file", str(path)]) == 2
    err = capsys.readouterr().err
    assert "not a valid trials file" in err and "change" in err and "shrink" in err
    assert main(["demo", "--trials", "changed", "--trials-file", str(path)]) == 2
    assert "built-in set" in capsys.readouterr().err


def test_changed_trial_set_is_built_in() -> None:
    from server.cli import _parse_trials

    assert _parse_trials("changed") == "changed" and _parse_trials("1,3") == [1, 3]
    kinds = {(t.sample, c.kind) for t in CHANGED.values() for c in t.change or []}
    assert {("branch", "cut"), ("fly", "cut"), ("branch", "shrink"), ("fly", "shrink")} <= kinds
    assert {("fly", "scale"), ("fly", "deform"), ("branch", "deform")} <= kinds
    sides = {c.spec.side for t in CHANGED.values() for c in t.change or [] if c.kind == "cut"}
    assert len(sides) >= 3
    for raw in changed_trials():  # the gains and poses of a TABLE II trial
        paper = TRIALS[raw["poses_of_table2_test"]]
        t = CHANGED[raw["test"]]
        assert t.sample == paper.sample and (t.lambda_t, t.lambda_r) == (
            paper.lambda_t,
            paper.lambda_r,
        )
        assert t.initial_pose == paper.initial_pose and t.reference() == paper.reference()


def test_changed_trial_records_its_change_and_true_scale_change() -> None:
    shrink = next(t for t in CHANGED.values() if t.change and t.change[0].kind == "shrink")
    r = run_trial(shrink, method="pca+icp", preset="quarter", max_iterations=2)
    doc = r.to_json()
    assert doc["change"] == [{"shrink": {"pct": 3.0}}]
    assert doc["true_scale_change_pct"] == pytest.approx(-3.0)
    np.testing.assert_allclose(doc["true_scale_change_axes_pct"], [-3.0] * 3, atol=1e-6)
    json.dumps(doc)  # plain JSON


def test_a_trial_without_a_reference_pose_is_refused_when_the_file_is_read(
    tmp_path, capsys
) -> None:
    path = tmp_path / "no-reference.json"
    trial = {"test": 7, "sample": "fly", "lambda_t": 3, "lambda_r": 0.5, "initial_pose": [0] * 6}
    path.write_text(json.dumps({"trials": [trial]}))
    assert main(["demo", "--trials-file", str(path), "--preset", "quarter"]) == 2
    err = capsys.readouterr().err
    assert "trial 7: give reference_pose" in err and "Traceback" not in err


def test_a_reference_that_shows_no_sample_fails_its_trial_in_words() -> None:
    """A reference taken with the sample out of the field of view segments nothing: that trial
    ends ``failed`` before any motion, saying why (returned, not raised: the run goes on)."""
    out_of_view = TRIALS[4].model_copy(update={"reference_pose": (9.0, 9.0, 0.0, 0.0, 0.0, 0.0)})
    doc = run_demo(
        trials=[out_of_view],
        methods=["pca+icp"],
        preset="quarter",
        calibration_error=CalibrationError(1.0, 0.2, seed=7),
        realism="rig",
        strategy="fast",
    )
    (only,) = doc["trials"]
    assert only["state"] == "failed" and only["iterations"] == 0
    assert "the reference cannot be used: only" in only["reason"]
    assert "field of view" in only["reason"]
