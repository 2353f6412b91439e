"""The hand-eye calibration procedure on a simulated rig (server.calibration.procedure), the
rig-file writer (comments kept), ``octservo calibrate`` and the admin route."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from kits.api_testkit import assert_problem, make_settings, running_app

from server.calibration.hand_eye import transform_error
from server.calibration.procedure import CalibrationFailed, CalibrationResult, run_calibration
from server.calibration.rig_file import write_calibration
from server.cli import main
from server.devices.interfaces import DeviceError
from server.devices.sim.rig import CalibrationError, SimulatedRig
from server.rigs import Rig, RigBusyError, load_rig_file

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _rig(
    *, preset: str = "quarter", realism: str = "ideal", seed: int = 0, error_deg: float = 5.0
) -> Rig:
    """A simulated rig whose controller's estimate is far off (5°, 1 mm): a calibration that
    merely echoed it would fail the tests."""
    sim = SimulatedRig(
        preset=preset,
        realism=realism,
        seed=seed,
        calibration_error=CalibrationError(error_deg, error_deg / 5.0, seed=3),
    )
    return Rig(
        scanner=sim.scanner,
        hexapod=sim.hexapod,
        T_oct_base_estimate=sim.calibration,
        preset=sim.preset,
        sim=sim,
    )


def test_the_procedure_recovers_the_rigs_hand_eye_and_leaves_the_robot_where_it_was() -> None:
    rig = _rig()
    assert rig.sim is not None
    rig.hexapod.move_absolute([0.5, -0.3, 0.2, 1.0, -1.0, 2.0])
    q0 = rig.hexapod.q().copy()
    seen: list[tuple[int, int]] = []
    result = run_calibration(
        rig, n_motions=8, step_deg=12.0, progress=lambda d, t, _w: seen.append((d, t))
    )
    # Far better than the estimate it started from (5°, 1 mm), even on the coarsest grid.
    rot_deg, trans_um = transform_error(result.T_oct_base, rig.sim.T_oct_base_true)
    assert result.rotation_error_deg == pytest.approx(rot_deg)
    assert result.translation_error_um == pytest.approx(trans_um)
    assert result.previous_rotation_error_deg == pytest.approx(5.0, abs=1e-6)
    assert rot_deg < 1.5
    assert trans_um < 150.0
    # The residuals say how well it explains the poses; every moved pose has one.
    assert 0.0 < result.residual_um < 30.0
    assert all(np.isfinite(m.residual_um) for m in result.motions[1:])
    assert len(result.motions) == 9 and result.motions[0].rotation_deg == (0.0, 0.0, 0.0)
    assert all(np.linalg.norm(m.rotation_deg) == pytest.approx(12.0) for m in result.motions[1:])
    # Back at the start, the rig free, rig time spent (moves and scans), progress to the end.
    assert np.allclose(rig.hexapod.q(), q0, atol=1e-9)
    assert rig.holder is None
    assert result.rig_time_s > 9 * 0.15
    assert seen[-1] == (10, 10) and len(seen) == 10
    # The rig's own estimate is left alone: adopting the result is the caller's choice.
    assert np.allclose(rig.T_oct_base_estimate, rig.sim.calibration)
    out = result.to_json()
    assert {"rotation_error_deg", "translation_error_um", "residual_um"} <= out.keys()
    json.dumps(out, allow_nan=False)  # strict JSON: the start pose has no residual, null


def test_a_busy_rig_is_refused_and_not_moved() -> None:
    rig = _rig()
    q0 = rig.hexapod.q().copy()
    rig.try_claim("servo job 3")
    with pytest.raises(RigBusyError, match="servo job 3"):
        run_calibration(rig, n_motions=3)
    assert np.array_equal(rig.hexapod.q(), q0)
    rig.release()


def test_motions_that_would_leave_the_workspace_are_refused_before_moving() -> None:
    rig = _rig()
    rig.hexapod.move_absolute([0.0, 0.0, 0.0, 0.0, 0.0, 29.0])  # W near its 30° limit
    q0 = rig.hexapod.q().copy()
    with pytest.raises(CalibrationFailed, match="home the hexapod"):
        run_calibration(rig, n_motions=4, step_deg=8.0)
    assert np.array_equal(rig.hexapod.q(), q0)
    assert rig.holder is None


def test_a_device_failing_mid_run_still_sends_the_robot_back(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rig = _rig()
    q0 = rig.hexapod.q().copy()
    acquire, calls = rig.scanner.acquire, []

    def flaky() -> object:
        calls.append(1)
        if len(calls) == 3:
            raise DeviceError("the scanner stopped answering")
        return acquire()

    monkeypatch.setattr(rig.scanner, "acquire", flaky)
    with pytest.raises(DeviceError, match="stopped answering"):
        run_calibration(rig, n_motions=4)
    assert np.allclose(rig.hexapod.q(), q0, atol=1e-9)
    assert rig.holder is None


def test_a_sample_that_cannot_be_seen_fails_in_words() -> None:
    rig = _rig()
    assert rig.sim is not None
    rig.sim.place_sample(T_oct_sample=np.eye(4))  # its centre at the volume's corner
    with pytest.raises(CalibrationFailed, match="field of view"):
        run_calibration(rig, n_motions=3)
    assert rig.holder is None


def test_bad_arguments_are_refused() -> None:
    rig = _rig()
    with pytest.raises(ValueError, match="at least 2 motions"):
        run_calibration(rig, n_motions=1)
    with pytest.raises(ValueError, match="step_deg"):
        run_calibration(rig, step_deg=45.0)
    assert rig.holder is None


# -- the rig file ---------------------------------------------------------------------------


def _quick_result() -> CalibrationResult:
    return run_calibration(_rig(), n_motions=3, step_deg=10.0)


def test_the_writer_updates_calibration_in_place_and_keeps_comments(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    shutil.copy(EXAMPLES / "sim.toml", path)
    before = path.read_text()
    result = _quick_result()
    write_calibration(path, result)
    after = path.read_text()
    # Every line of the file as the lab wrote it is still there, comments included.
    for line in before.splitlines():
        assert line in after
    config = load_rig_file(path)
    assert config.calibration is not None
    assert np.allclose(config.calibration.matrix, result.T_oct_base, atol=1e-9)
    assert config.calibration.method == "opencv-park"
    assert config.calibration.residual_um == pytest.approx(result.residual_um, abs=1e-3)
    # A second calibration replaces the table (one table, its comment and a key's kept) ...
    text = after.replace("method = ", "# the solver\nmethod = ")
    path.write_text(text)
    write_calibration(path, result)
    again = path.read_text()
    assert again.count("\n[calibration]") == 1
    assert "# the solver" in again
    assert "hand-eye calibration, written by `octservo calibrate`" in again
    # ... and drops the simulator's errors when a result has none (a real rig's).
    real = dataclasses.replace(result, rotation_error_deg=None, translation_error_um=None)
    write_calibration(path, real)
    assert "rotation_error_deg" not in path.read_text()
    assert not list(tmp_path.glob(".*tmp*"))  # the atomic write left nothing behind


def test_the_writer_refuses_a_broken_file_and_leaves_it(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text("[rig\nid = 'x'\n")
    with pytest.raises(ValueError, match="not a TOML file"):
        write_calibration(path, _quick_result())
    assert path.read_text() == "[rig\nid = 'x'\n"


# -- octservo calibrate -----------------------------------------------------------------------


def test_cli_calibrates_a_rig_file_and_writes_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "sim.toml"
    text = (EXAMPLES / "sim.toml").read_text().replace('preset = "half"', 'preset = "quarter"')
    path.write_text(text)
    out = tmp_path / "calibration.json"
    rc = main(["calibrate", "--rig", str(path), "--json", str(out), "--motions", "4"])
    assert rc == 0, capsys.readouterr().err
    data = json.loads(out.read_text())
    assert {"rotation_error_deg", "translation_error_um", "residual_um"} <= data.keys()
    assert data["rotation_error_deg"] < 2.0 and data["written"] is True
    assert data["rig_id"] == "sim-1" and data["n_motions"] == 4
    config = load_rig_file(path)
    assert config.calibration is not None
    assert np.allclose(config.calibration.matrix, data["T_oct_base"])
    assert "# octservo rig file" in path.read_text()  # its comments kept
    # --no-write leaves the file alone.
    before = path.read_text()
    assert main(["calibrate", "--rig", str(path), "--no-write", "--motions", "3"]) == 0
    assert path.read_text() == before


def test_cli_refuses_sim_flags_with_a_rig_file_and_a_missing_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["calibrate", "--rig", str(EXAMPLES / "sim.toml"), "--preset", "full"]) == 2
    assert "--preset" in capsys.readouterr().err
    assert main(["calibrate", "--rig", str(tmp_path / "none.toml")]) == 2
    assert "no such rig file" in capsys.readouterr().err


# -- the admin route --------------------------------------------------------------------------


def _wait(api: object, *, timeout_s: float = 120.0) -> dict[str, object]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        run = api.get("/api/v1/admin/calibration").json()
        if run["state"] != "running":
            return run  # type: ignore[no-any-return]
        time.sleep(0.1)
    raise AssertionError("the calibration did not end")


def test_admin_route_runs_a_calibration_in_the_background(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path / "d")) as api:
        assert_problem(api.get("/api/v1/admin/calibration"), 404)
        body = {"n_motions": 4, "step_deg": 10.0}
        assert_problem(api.post("/api/v1/admin/calibration", json=body, role="operator"), 403)
        r = api.post("/api/v1/admin/calibration", json=body)
        assert r.status_code == 202, r.text
        assert r.json()["state"] == "running"
        # The rig is claimed until it ends: a second one, or a job, gets a 409.
        busy = api.post("/api/v1/admin/calibration", json=body)
        if busy.status_code != 202:  # (unless the first already ended)
            assert "calibration" in assert_problem(busy, 409)["detail"]
        run = _wait(api)
        assert run["state"] == "succeeded", run
        result = run["result"]
        assert isinstance(result, dict)
        assert result["rotation_error_deg"] < 2.0
        assert result["residual_um"] > 0.0
        assert run["applied"] is False
        assert api.ctx.rig.holder is None
        audit = api.get("/api/v1/audit", params={"target": "rig/0"}).json()["items"]
        assert {"calibration.start", "calibration.end"} <= {e["action"] for e in audit}


def test_admin_route_applies_a_result_and_refuses_a_busy_rig(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path / "d")) as api:
        rig = api.ctx.rig
        rig.try_claim("servo job 7")
        assert (
            "servo job 7"
            in assert_problem(api.post("/api/v1/admin/calibration", json={"n_motions": 3}), 409)[
                "detail"
            ]
        )
        rig.release()
        r = api.post("/api/v1/admin/calibration", json={"n_motions": 4, "apply": True})
        assert r.status_code == 202, r.text
        run = _wait(api)
        assert run["state"] == "succeeded" and run["applied"] is True
        assert run["rig_file_written"] is False  # the implicit simulated rig has no file
        assert np.allclose(rig.T_oct_base_estimate, run["result"]["T_oct_base"])  # type: ignore[index]
        assert_problem(api.post("/api/v1/admin/calibration", json={"n_motions": 99}), 422)
        # Adopting a calibration takes a JSON true, not a word that reads as one.
        words = assert_problem(
            api.post("/api/v1/admin/calibration", json={"n_motions": 4, "apply": "yes"}), 422
        )
        assert "true or false" in str(words), words


# -- the issue's target (slow) ----------------------------------------------------------------


@pytest.mark.slow
def test_rig_realism_half_preset_meets_the_issues_target() -> None:
    """Issue 10: at ``rig`` realism the recovered calibration is within 0.1° and 20 µm of the
    truth, with the CLI's default motions (docs/deployment.md has the measured spread)."""
    from server.calibration.cli import DEFAULT_MOTIONS, DEFAULT_STEP_DEG, DEFAULT_STEP_MM

    rig = _rig(preset="half", realism="rig", seed=2, error_deg=1.0)
    result = run_calibration(
        rig, n_motions=DEFAULT_MOTIONS, step_deg=DEFAULT_STEP_DEG, step_mm=DEFAULT_STEP_MM
    )
    assert result.rotation_error_deg is not None and result.translation_error_um is not None
    assert result.rotation_error_deg < 0.1
    assert result.translation_error_um < 20.0
