"""The use cases called directly, without HTTP (``server.services``): refusals in words before
anything moves or is stored, the emergency stop's epoch at a start, a placement put back on a
refusal, a job's reads from memory or the store, a run's parameters resolved once, the
refusals' problems, and one vocabulary for the layers.

The app's own parts serve as the context (``running_app``'s ``AppContext``; the async use
cases run on its event loop, ``api.client.portal``); the HTTP answers themselves are the API
suites' (test_api_*.py, test_faults_*.py)."""

from __future__ import annotations

import ast
import dataclasses
import functools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from kits.api_testkit import REFERENCE_POSE, make_settings, register_and_acquire, running_app

import server.estimation.estimator as estimator
import server.servo.params as servo_params
from server.api.problems import service_problem
from server.core.vocabulary import JobState
from server.devices.interfaces import HaltReport
from server.devices.sim.hexapod import SimulatedHexapod
from server.geometry.transforms import pose_to_T
from server.services import placement, repositioning, robot
from server.services.errors import (
    Conflict,
    DeviceFailure,
    InsufficientStorage,
    NotFound,
    StorageRefused,
    Unprocessable,
)
from server.services.events import JobEvent, state_event
from server.services.job_reads import JobReads
from server.services.job_records import job_view
from server.servo.loop import Reference, ServoLoop
from server.servo.params import ServoParams
from server.servo.safety import SafetyEnvelope
from server.store import models
from server.store.db import open_database
from server.store.models import ServoJob


def _jobs(ctx: Any) -> list[ServoJob]:
    with ctx.db.session() as s:
        return list(s.scalars(sa.select(ServoJob)))


# -- one vocabulary -------------------------------------------------------------------------
def _definitions(name: str) -> list[str]:
    """Where the server's modules define ``name`` at their top level (a class or an
    assignment; an import is a use)."""
    found = []
    for path in sorted((Path(__file__).parents[2] / "server").rglob("*.py")):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ClassDef) and node.name == name:
                found.append(path.name)
            targets = node.targets if isinstance(node, ast.Assign) else []
            if isinstance(node, ast.AnnAssign):
                targets = [node.target]
            if any(isinstance(t, ast.Name) and t.id == name for t in targets):
                found.append(path.name)
    return found


def test_a_job_state_and_a_pose_method_are_defined_once() -> None:
    """One definition each, which the store, the servo and the API import (the JobState was a
    StrEnum in the store and a Literal in the servo; Method a Literal in the estimator, the
    servo's parameters and the API's schemas)."""
    assert _definitions("JobState") == ["vocabulary.py"]
    assert _definitions("Method") == ["estimator.py"]
    assert models.JobState is JobState and servo_params.JobState is JobState
    assert servo_params.Method is estimator.Method


def test_the_stored_job_states_are_the_enums(tmp_path: Path) -> None:
    """The database's CHECK constraint (its migrations) takes each state's value, and only
    those: the one enum names what is stored."""
    with open_database(tmp_path) as db, db.engine.connect() as c:
        # A job row needs a biopsy, which needs a sample: check the constraint on its own.
        sql = c.execute(
            sa.text("SELECT sql FROM sqlite_master WHERE name = 'servo_job'")
        ).scalar_one()
    listed = sql[sql.index("state IN (") :].split(")")[0]
    assert sorted(v.strip(" '") for v in listed.removeprefix("state IN (").split(",")) == sorted(
        s.value for s in JobState
    )


# -- a run's parameters, resolved once ------------------------------------------------------
@pytest.mark.parametrize(
    "params",
    [
        ServoParams(),
        ServoParams(method="pca"),
        ServoParams(strategy="fast"),
        ServoParams(tol_t_mm=0.01, lambda_t=1.0, control_step_s=0.5),
    ],
)
def test_resolve_fills_in_the_rules_in_force_once(params: ServoParams) -> None:
    safety = SafetyEnvelope()
    resolved = params.resolve(safety)
    assert (resolved.params.tol_t_mm, resolved.params.tol_r_deg) == params.tolerances()
    assert resolved.dt_s == params.dt_s(safety)
    # What the request asked is kept as asked; only the tolerances are filled in.
    assert resolved.params.control_step_s == params.control_step_s
    assert dataclasses.replace(resolved.params, tol_t_mm=None, tol_r_deg=None) == (
        dataclasses.replace(params, tol_t_mm=None, tol_r_deg=None)
    )


def test_resolve_refuses_gains_the_rig_cannot_take() -> None:
    safety = SafetyEnvelope()
    with pytest.raises(ValueError, match=f"{safety.max_gain_step:.3g}"):
        ServoParams(lambda_t=3.0, control_step_s=0.62).resolve(safety)
    ServoParams(lambda_t=3.0, control_step_s=0.62).resolve(None)  # the bare bound, 2, takes it


def test_the_loop_runs_resolved_params_without_resolving_them_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    resolved = ServoParams(acquire_followup=False).resolve(SafetyEnvelope())

    def refused(*_a: Any, **_k: Any) -> Any:
        raise AssertionError("the loop worked the parameters out again")

    monkeypatch.setattr(ServoParams, "dt_s", refused)
    monkeypatch.setattr(ServoParams, "resolve", refused)
    hexapod = SimulatedHexapod(seed=1)
    loop = ServoLoop(
        scanner=object(),  # type: ignore[arg-type]
        hexapod=hexapod,
        T_oct_base_estimate=np.eye(4),
        reference=Reference(T_oct_sample=pose_to_T(REFERENCE_POSE), estimator=object()),  # type: ignore[arg-type]
        params=resolved,
        safety=SafetyEnvelope(),
    )
    assert loop.params is resolved.params and loop.dt_s == resolved.dt_s


# -- the refusals' problems -----------------------------------------------------------------
def test_each_refusal_is_answered_as_its_problem() -> None:
    class StaleThing(Conflict):
        """A refusal of a kind the API does not list: answered as its base's."""

    cases = [
        (NotFound.of("biopsy", 7), 404, {}),
        (StaleThing("stale", kind="stale-thing"), 409, {}),
        (Unprocessable("no", kind="unstable-gains"), 422, {}),
        (DeviceFailure("lost", kind="device", retry_after_s=5), 503, {"Retry-After": "5"}),
        (
            StorageRefused("ro", kind="storage-read-only", retry_after_s=10),
            503,
            {"Retry-After": "10"},
        ),
        (InsufficientStorage("full", kind="insufficient-storage"), 507, {}),
    ]
    for exc, status, headers in cases:
        problem = service_problem(exc)
        assert (problem.status, problem.kind, problem.detail) == (status, exc.kind, exc.detail)
        assert problem.headers == headers
    assert NotFound.of("biopsy", 7).detail == "there is no biopsy 7"
    extra = {"fault": "stopped", "halt_confirmed": False}
    assert service_problem(DeviceFailure("x", kind="halt-unconfirmed", extra=extra)).extra == extra


# -- repositioning --------------------------------------------------------------------------
def test_a_start_is_refused_on_a_faulted_hexapod_before_anything_is_stored(
    tmp_path: Path,
) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ctx = api.ctx
        ids = register_and_acquire(api)
        ctx.rig.hexapod.stop()  # faulted until cleared, as after an emergency stop
        q0 = ctx.rig.hexapod.q().copy()
        with ctx.db.session() as s, pytest.raises(Conflict) as refused:
            repositioning.start_repositioning(
                ctx, s, biopsy_id=ids["biopsy"], params=ServoParams(), actor="test"
            )
        assert refused.value.kind == "hexapod-fault"
        assert ctx.rig.hexapod.fault is not None and ctx.rig.hexapod.fault in refused.value.detail
        assert _jobs(ctx) == [] and ctx.rig.holder is None and ctx.runner.active is None
        assert np.array_equal(ctx.rig.hexapod.q(), q0)


def test_a_start_with_gains_the_rig_cannot_take_is_refused_in_words(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ctx = api.ctx
        ids = register_and_acquire(api)
        with ctx.db.session() as s, pytest.raises(Unprocessable) as refused:
            repositioning.start_repositioning(
                ctx,
                s,
                biopsy_id=ids["biopsy"],
                params=ServoParams(lambda_t=3.0, control_step_s=1.0),
                actor="test",
            )
        safety = ctx.rig.safety
        assert refused.value.kind == "unstable-gains"
        assert f"off by up to {safety.calibration_error_deg:g}°" in refused.value.detail
        assert _jobs(ctx) == [] and ctx.rig.holder is None


def test_an_emergency_stop_while_a_job_is_set_up_stores_it_stopped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The stop comes between the request's start (its epoch read) and the loop's start: the
    job never runs, is stored ``stopped``, and the rig is free again."""
    with running_app(make_settings(tmp_path)) as api:
        ctx = api.ctx
        ids = register_and_acquire(api)
        build = repositioning.build_reference

        def stop_then_build(*args: Any, **kw: Any) -> Any:
            ctx.runner.emergency_stop(reason="emergency stop by a test")
            return build(*args, **kw)

        monkeypatch.setattr(repositioning, "build_reference", stop_then_build)
        with ctx.db.session() as s, pytest.raises(Conflict) as refused:
            repositioning.start_repositioning(
                ctx, s, biopsy_id=ids["biopsy"], params=ServoParams(), actor="test"
            )
        assert refused.value.kind == "emergency-stopped"
        [job] = _jobs(ctx)
        assert job.state is JobState.STOPPED and "emergency stop" in (job.reason or "")
        assert job.started_at is None and ctx.runner.active is None and ctx.rig.holder is None


# -- a job's reads --------------------------------------------------------------------------
class _Held:
    def __init__(self, view: ServoJob, events: list[JobEvent]) -> None:
        self.view, self.events = view, events


class _Runner:
    """The runner's side of the reads: holds what a test gives it."""

    def __init__(self) -> None:
        self.jobs: dict[int, _Held] = {}

    def held(self, job_id: int) -> _Held | None:
        return self.jobs.get(job_id)

    def held_views(self) -> dict[int, ServoJob]:
        return {i: h.view for i, h in self.jobs.items()}

    def trace(self, job_id: int) -> list[Any] | None:
        return [] if job_id in self.jobs else None

    def events_after(self, job_id: int, after: int) -> tuple[ServoJob, list[JobEvent]] | None:
        held = self.jobs.get(job_id)
        return None if held is None else (held.view, [e for e in held.events if e.id > after])


def test_a_jobs_reads_come_from_memory_while_held_else_from_the_store(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ctx = api.ctx
        ids = register_and_acquire(api)
        with ctx.db.session() as s:
            job = repositioning.start_repositioning(
                ctx, s, biopsy_id=ids["biopsy"], params=ServoParams(max_iterations=3), actor="t"
            )
        assert ctx.runner.wait(job.id, 60) and ctx.writer.flush(30)
        runner = _Runner()
        reads = JobReads(runner=runner, db=ctx.db, events=ctx.events)  # type: ignore[arg-type]
        stored = reads.view(job.id)
        assert stored.state.terminal and len(reads.trace(job.id)[1]) == stored.iteration
        # Held: memory wins over the store, for every read.
        view = job_view(stored, state=JobState.RUNNING, iteration=99)
        queued = state_event(view, JobState.QUEUED, n_iterations=0)
        runner.jobs[job.id] = _Held(view, [queued])
        assert reads.view(job.id) is view and reads.held_view(job.id) is view
        assert reads.trace(job.id) == (view, [])
        with ctx.db.session() as s:
            assert reads.page(s, state=None, offset=0, limit=10) == ([view], 1)
        got = api.client.portal.call(functools.partial(_first, reads, job.id))
        assert got == [queued]
        # Let go: the store answers again.
        del runner.jobs[job.id]
        assert reads.view(job.id).iteration == stored.iteration
        with pytest.raises(NotFound, match="there is no servo job 999"):
            reads.view(999)
        with pytest.raises(NotFound):
            api.client.portal.call(functools.partial(_first, reads, 999))


async def _first(reads: JobReads, job_id: int) -> list[JobEvent]:
    """The first event of the job's stream (a held job that runs on has more)."""
    async for event in reads.follow(job_id):
        return [event]
    return []


# -- placement and the robot ----------------------------------------------------------------
def test_a_placement_out_of_view_leaves_the_sample_where_it_was(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ctx = api.ctx
        sim = ctx.rig.sim
        before = (sim.sample, sim.T_platform_mesh.copy())
        with pytest.raises(Unprocessable) as refused:
            placement.place_sample(ctx, actor="t", pose=[0.1, 0.1, 1.0, 0.0, 0.0, 0.0])
        assert refused.value.kind == "out-of-view"
        assert sim.sample is before[0] and np.array_equal(sim.T_platform_mesh, before[1])
        assert ctx.rig.holder is None


def test_the_emergency_stop_answers_halted_only_when_the_controller_confirms(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ctx = api.ctx
        halted = api.client.portal.call(functools.partial(robot.emergency_stop, ctx, actor="t"))
        assert halted.fault is not None and halted.halted_q is not None
        ctx.rig.hexapod.clear_fault()
        lost = HaltReport(confirmed=False, detail="the link is lost")
        monkeypatch.setattr(ctx.rig.hexapod, "stop", lambda: lost)
        with pytest.raises(DeviceFailure) as unconfirmed:
            api.client.portal.call(functools.partial(robot.emergency_stop, ctx, actor="t"))
        assert unconfirmed.value.kind == "halt-unconfirmed"
        assert unconfirmed.value.extra["halt_confirmed"] is False
        assert "NOT confirmed: the link is lost" in unconfirmed.value.detail
        assert ctx.writer.flush(10)
        with ctx.db.session() as s:
            audited = [a.detail for a in s.scalars(sa.select(models.AuditEvent))]
        assert [d["halt_confirmed"] for d in audited if "halt_confirmed" in d] == [True, False]


def test_a_jog_too_large_is_refused_before_the_rig_is_claimed_or_audited(tmp_path: Path) -> None:
    with running_app(make_settings(tmp_path)) as api:
        ctx = api.ctx
        q0 = ctx.rig.hexapod.q().copy()
        step = ctx.rig.safety.max_step_mm
        with pytest.raises(Unprocessable) as refused:
            robot.jog(ctx, actor="t", translation_mm=[step, step, 0.0], rotation_deg=[0, 0, 0])
        assert refused.value.kind == "jog-too-large"
        with ctx.db.session() as s:
            assert not list(
                s.scalars(
                    sa.select(models.AuditEvent).where(models.AuditEvent.action.like("robot.%"))
                )
            )
        assert np.array_equal(ctx.rig.hexapod.q(), q0) and ctx.rig.holder is None


def test_the_near_limit_words_name_the_axes_the_room_calls_near() -> None:
    limits = SimulatedHexapod(seed=0).limits
    q = np.zeros(6)
    assert robot.limit_warning(q, limits) is None
    q[2] = limits.q_max[2] - 0.01
    q[4] = limits.q_min[4] + 0.01
    near = [a.axis for a in robot.workspace_room(q, limits) if a.near_limit]
    words = robot.limit_warning(q, limits)
    assert near == ["Z", "V"] and words is not None
    assert [axis for axis in robot.AXES if f"{axis} = " in words] == near
