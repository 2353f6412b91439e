"""Prometheus metrics of one server (one rig): servo iteration period (compute and rig time),
stage timings, current error (its norms; each degree of freedom while a job runs), estimate
noise (the innovation of each estimate against its prediction, rejected estimates, ICP's
residual), convergence time and iterations, faults (the hexapod's, the devices' connection,
failed store writes), and the rig's job counts by state (read from the store at each scrape,
so they survive a restart; on a database several rigs share, only this rig's jobs).

Every sample carries a ``rig`` label (``Settings``/the rig file's id, ``sim`` by default), so
that one Prometheus scraping a lab's servers, and ``deploy/grafana/octservo.json``, tell
the rigs apart without relabelling. ``octservo_rig_info{rig="…", rig_file="…"} 1`` names
the rig's file.

Each app has its own ``CollectorRegistry`` (tests start several apps in one process).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from server.servo.loop import IterationRecord
from server.store.models import DEFAULT_RIG_ID, JobState, ServoJob

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

# A full-size volume takes ~0.1-2.5 s to acquire; a quarter preset a few ms.
_STAGE_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_PERIOD_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 30.0)
_CONVERGE_BUCKETS = (1.0, 2.5, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0)
_ITERATION_BUCKETS = (5, 10, 20, 30, 50, 75, 100, 150, 200, 300, 500)
_INNOVATION_MM_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)
_INNOVATION_DEG_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)
_COMPONENTS = ("t_x_mm", "t_y_mm", "t_z_mm", "theta_u_x_deg", "theta_u_y_deg", "theta_u_z_deg")
#: The ``dof`` labels of the per-DoF error: translations (in µm), then θu's components (in °).
DOFS_T = ("tx", "ty", "tz")
DOFS_R = ("rx", "ry", "rz")


class _JobStates(Collector):
    def __init__(self, db: Any, rig_id: str) -> None:
        self._db = db
        self._rig_id = rig_id

    def collect(self) -> Iterator[GaugeMetricFamily]:
        family = GaugeMetricFamily(
            "octservo_jobs", "This rig's servo jobs in the store, by state", labels=["state"]
        )
        with self._db.session() as session:
            counts = dict(
                session.execute(
                    sa.select(ServoJob.state, sa.func.count())
                    .where(ServoJob.rig_id == self._rig_id)
                    .group_by(ServoJob.state)
                ).all()
            )
        for state in JobState:
            family.add_metric([state.value], float(counts.get(state, 0)))
        yield family


class Metrics:
    """The server's metrics; ``observe_iteration`` is called from the job's thread."""

    def __init__(
        self, db: Any, *, rig_id: str = DEFAULT_RIG_ID, rig_file: Path | None = None
    ) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.rig = Info("octservo_rig", "The rig this server drives", registry=r)
        # The file's name only: /metrics is no place for a server path.
        self.rig.info({"rig": rig_id, "rig_file": rig_file.name if rig_file else ""})
        # In this order on /metrics: the servo loop's, the jobs', the estimates', the store's.
        self._add_servo_metrics(r)
        self._add_job_metrics(r)
        self._add_estimate_metrics(r)
        r.register(_JobStates(db, rig_id))
        self._rig_id = rig_id
        self._faults = _Faults()
        r.register(self._faults)
        self._labelled = _RigLabelled(r, rig_id)
        self._started_at: float | None = None
        self._last_time_s: float | None = None
        self._last_rig_time_s = 0.0
        self._iterations_of_job = 0

    def _add_servo_metrics(self, r: CollectorRegistry) -> None:
        """Each iteration's periods and stages, and the current feature error (NaN: none yet)."""
        self.iteration_period = Histogram(
            "octservo_servo_iteration_period_seconds",
            "Compute wall time between two servo iterations (acquire, estimate, control, move)",
            buckets=_PERIOD_BUCKETS,
            registry=r,
        )
        self.iteration_rig = Histogram(
            "octservo_servo_iteration_rig_seconds",
            "Rig time of one servo iteration (acquisition, compute, move and settling)",
            buckets=_PERIOD_BUCKETS,
            registry=r,
        )
        self.stage = Histogram(
            "octservo_servo_stage_seconds",
            "Duration of each stage of a servo iteration",
            ["stage"],
            buckets=_STAGE_BUCKETS,
            registry=r,
        )
        self.iterations = Counter("octservo_servo_iterations", "Servo iterations done", registry=r)
        self.error = Gauge(
            "octservo_servo_error",
            "Current feature error, reference - current (mm and degrees)",
            ["component"],
            registry=r,
        )
        self.error_t = Gauge(
            "octservo_servo_translation_error_mm", "Norm of the translation error", registry=r
        )
        self.error_r = Gauge(
            "octservo_servo_rotation_error_deg", "Norm of the rotation error |θu|", registry=r
        )
        # In display units, one unit per family: a repositioning ends a few µm off, which
        # reads 0.004 in mm; a series only while a job runs (no stale error between jobs).
        self.dof_error_um = Gauge(
            "octservo_servo_dof_error_um",
            "Current translation error per degree of freedom, reference - current, while a "
            "job runs",
            ["dof"],
            registry=r,
        )
        self.dof_error_deg = Gauge(
            "octservo_servo_dof_error_deg",
            "Current rotation error (θu) per degree of freedom, reference - current, while a "
            "job runs",
            ["dof"],
            registry=r,
        )
        for c in _COMPONENTS:
            self.error.labels(component=c).set(math.nan)
        self.error_t.set(math.nan)
        self.error_r.set(math.nan)

    def _add_job_metrics(self, r: CollectorRegistry) -> None:
        """The jobs this process ran: running now, their ends, what a convergence took."""
        self.job_running = Gauge(
            "octservo_job_running", "1 while a servo job runs on this rig", registry=r
        )
        self.acquisitions = Counter(
            "octservo_reference_acquisitions", "Reference C-scans acquired", registry=r
        )
        self.jobs_ended = Counter(
            "octservo_jobs_ended", "Servo jobs that ended in this process", ["state"], registry=r
        )
        # Each end state at 0 from the start: a series whose first sample is already 1 has
        # no increase for Prometheus, so the first job of a state would never show.
        for state in JobState:
            if state.terminal:
                self.jobs_ended.labels(state=state.value)
        self.convergence_rig = Histogram(
            "octservo_job_convergence_rig_seconds",
            "Rig time a converged job took (acquisitions, moves, settling)",
            buckets=_CONVERGE_BUCKETS,
            registry=r,
        )
        self.convergence_wall = Histogram(
            "octservo_job_convergence_seconds",
            "Wall time a converged job took, from running to converged",
            buckets=_CONVERGE_BUCKETS,
            registry=r,
        )
        self.convergence_iterations = Histogram(
            "octservo_job_convergence_iterations",
            "Iterations a converged job took",
            buckets=_ITERATION_BUCKETS,
            registry=r,
        )

    def _add_estimate_metrics(self, r: CollectorRegistry) -> None:
        """The estimates' noise: innovations against the prediction, rejections, ICP's
        residual (NaN: none yet)."""
        self.innovation_mm = Histogram(
            "octservo_estimate_innovation_mm",
            "Estimate noise: distance of each estimated centroid from its prediction",
            buckets=_INNOVATION_MM_BUCKETS,
            registry=r,
        )
        self.innovation_deg = Histogram(
            "octservo_estimate_innovation_deg",
            "Estimate noise: angle of each estimated orientation from its prediction",
            buckets=_INNOVATION_DEG_BUCKETS,
            registry=r,
        )
        self.rejected = Counter(
            "octservo_estimates_rejected",
            "Estimates beyond what the step and the measured noise explain (not servoed to)",
            registry=r,
        )
        self.icp_rmse = Gauge(
            "octservo_estimate_icp_rmse_mm", "ICP residual of the latest estimate", registry=r
        )
        self.icp_rmse.set(math.nan)

    def job_started(self) -> None:
        self.job_running.set(1)
        self._last_time_s = None
        self._last_rig_time_s = 0.0  # the loop's rig time starts at 0
        self._iterations_of_job = 0
        self._started_at = time.monotonic()

    def job_ended(self, state: str) -> None:
        self.job_running.set(0)
        self.dof_error_um.clear()
        self.dof_error_deg.clear()
        self.jobs_ended.labels(state=state).inc()
        if state == "converged" and self._started_at is not None:
            self.convergence_wall.observe(time.monotonic() - self._started_at)
            self.convergence_rig.observe(self._last_rig_time_s)
            self.convergence_iterations.observe(self._iterations_of_job)
        self._started_at = None

    def watch(
        self,
        *,
        hexapod: Any = None,
        scanner: Any = None,
        writer: Any = None,
    ) -> None:
        """Read the rig's fault state and the store writer's failures at each scrape."""
        self._faults.hexapod, self._faults.scanner, self._faults.writer = hexapod, scanner, writer

    def observe_iteration(self, record: IterationRecord) -> None:
        if self._last_time_s is not None:
            self.iteration_period.observe(max(record.time_s - self._last_time_s, 0.0))
        self._last_time_s = record.time_s
        self.iteration_rig.observe(max(record.rig_time_s - self._last_rig_time_s, 0.0))
        self._last_rig_time_s = record.rig_time_s
        self.iterations.inc()
        self._iterations_of_job += 1
        self.innovation_mm.observe(max(float(record.innovation_mm), 0.0))
        self.innovation_deg.observe(max(float(record.innovation_deg), 0.0))
        if record.rejected:
            self.rejected.inc()
        if record.icp_rmse_mm is not None:
            self.icp_rmse.set(float(record.icp_rmse_mm))
        for stage, seconds in record.timings_s.items():
            self.stage.labels(stage=stage).observe(float(seconds))
        e = np.asarray(record.error, dtype=np.float64)
        for c, v in zip(_COMPONENTS, e, strict=True):
            self.error.labels(component=c).set(float(v))
        for dof, v in zip(DOFS_T, e[:3], strict=True):
            self.dof_error_um.labels(dof=dof).set(float(v) * 1000.0)
        for dof, v in zip(DOFS_R, e[3:], strict=True):
            self.dof_error_deg.labels(dof=dof).set(float(v))
        self.error_t.set(float(np.linalg.norm(e[:3])))
        self.error_r.set(float(np.linalg.norm(e[3:])))

    def render(self) -> bytes:
        return generate_latest(self._labelled)


class _Faults(Collector):
    """Faults read at scrape time from the devices and the store writer."""

    def __init__(self) -> None:
        self.hexapod: Any = None
        self.scanner: Any = None
        self.writer: Any = None

    def collect(self) -> Iterator[Metric]:
        faulted = GaugeMetricFamily(
            "octservo_hexapod_faulted", "1 while the hexapod is faulted (refuses moves)"
        )
        connected = GaugeMetricFamily(
            "octservo_device_connected", "1 while the device answers", labels=["device"]
        )
        failures = CounterMetricFamily(
            "octservo_store_write_failures",
            "Failed attempts of the store writer (retried; a job stops if they persist)",
        )
        backlog = GaugeMetricFamily(
            "octservo_store_write_backlog", "Writes queued for the store (trace rows, ends)"
        )
        if self.hexapod is not None:
            faulted.add_metric([], float(_safe(lambda: self.hexapod.fault is not None, True)))
            connected.add_metric(["hexapod"], float(_safe(lambda: self.hexapod.connected, False)))
            yield faulted
        if self.scanner is not None:
            connected.add_metric(["scanner"], float(_safe(lambda: self.scanner.connected, False)))
        if self.hexapod is not None or self.scanner is not None:
            yield connected
        if self.writer is not None:
            failures.add_metric([], float(self.writer.failures))
            backlog.add_metric([], float(self.writer.backlog()))
            yield failures
            yield backlog


def _safe(read: Callable[[], bool], default: bool) -> bool:
    # A device that raises on a status read is reported, never breaks the scrape.
    try:
        return bool(read())
    except Exception:
        return default


class _RigLabelled:
    """The registry's samples with ``rig="<id>"`` added (first) to each: the one label that
    tells a lab's rigs apart, without a label argument on every metric."""

    def __init__(self, registry: CollectorRegistry, rig_id: str) -> None:
        self._registry = registry
        self._rig_id = rig_id

    def collect(self) -> Iterator[Metric]:
        for family in self._registry.collect():
            family.samples = [
                s._replace(labels={"rig": self._rig_id, **s.labels}) for s in family.samples
            ]
            yield family
