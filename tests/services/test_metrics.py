"""The server's metrics as Prometheus reads them (issue 26): the error of each degree of
freedom in its display unit while a job runs and gone at its end; every end state's counter
at 0 before its first job, so that Prometheus's ``increase`` counts that first job."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from server.core.vocabulary import JobState
from server.services.metrics import Metrics
from server.servo.records import IterationRecord
from server.store import open_database


def _record(error: list[float], *, iteration: int = 0) -> IterationRecord:
    z = np.zeros(3)
    return IterationRecord(
        iteration=iteration,
        time_s=0.1 * iteration,
        rig_time_s=0.5 * iteration,
        T_oct_sample=np.eye(4),
        error=np.asarray(error, dtype=np.float64),
        v_c=np.zeros(6),
        sample_twist=np.zeros(6),
        move_translation_mm=z,
        move_rotation_deg=z,
        step_scale=1.0,
        robot_q=np.zeros(6),
        n_points=100,
        touches_fov_border=False,
        timings_s={"acquire": 0.01},
        icp_rmse_mm=0.004,
    )


def _samples(metrics: Metrics, name: str) -> dict[tuple[tuple[str, str], ...], float]:
    """``name``'s samples as the scrape gives them: labels (sorted, rig included) -> value."""
    out: dict[tuple[tuple[str, str], ...], float] = {}
    for family in text_string_to_metric_families(metrics.render().decode()):
        for s in family.samples:
            if s.name == name:
                out[tuple(sorted(s.labels.items()))] = s.value
    return out


def test_each_degree_of_freedom_in_its_unit_while_a_job_runs(tmp_path: Path) -> None:
    with open_database(tmp_path / "d") as db:
        metrics = Metrics(db, rig_id="rig-3")
        assert _samples(metrics, "octservo_servo_dof_error_um") == {}  # no job yet
        metrics.job_started()
        # 4 µm, -0.4 µm, 12 µm; 0.05°, -0.02°, 1.5° (reference - current, mm and degrees)
        metrics.observe_iteration(_record([0.004, -0.0004, 0.012, 0.05, -0.02, 1.5]))
        um = _samples(metrics, "octservo_servo_dof_error_um")
        deg = _samples(metrics, "octservo_servo_dof_error_deg")
        want_um = {"tx": 4.0, "ty": -0.4, "tz": 12.0}
        want_deg = {"rx": 0.05, "ry": -0.02, "rz": 1.5}
        assert um == {(("dof", d), ("rig", "rig-3")): pytest.approx(v) for d, v in want_um.items()}
        assert deg == {
            (("dof", d), ("rig", "rig-3")): pytest.approx(v) for d, v in want_deg.items()
        }
        # The next iteration replaces them.
        metrics.observe_iteration(_record([0.001, 0, 0, 0, 0, -0.25], iteration=1))
        assert _samples(metrics, "octservo_servo_dof_error_um")[
            (("dof", "tx"), ("rig", "rig-3"))
        ] == pytest.approx(1.0)
        assert _samples(metrics, "octservo_servo_dof_error_deg")[
            (("dof", "rz"), ("rig", "rig-3"))
        ] == pytest.approx(-0.25)
        metrics.job_ended("converged")
        # Gone at the job's end: a series between jobs would show a stale error as current.
        assert _samples(metrics, "octservo_servo_dof_error_um") == {}
        assert _samples(metrics, "octservo_servo_dof_error_deg") == {}


def test_every_end_state_is_counted_from_zero(tmp_path: Path) -> None:
    with open_database(tmp_path / "d") as db:
        metrics = Metrics(db, rig_id="rig-3")
        ends = {
            dict(k)["state"]: v for k, v in _samples(metrics, "octservo_jobs_ended_total").items()
        }
        terminal = {s.value for s in JobState if s.terminal}
        assert ends == dict.fromkeys(terminal, 0.0)
        metrics.job_started()
        metrics.job_ended("converged")
        ends = {
            dict(k)["state"]: v for k, v in _samples(metrics, "octservo_jobs_ended_total").items()
        }
        assert ends["converged"] == 1.0
        assert all(v == 0.0 for s, v in ends.items() if s != "converged")
