"""`octservo bench soak`: many consecutive repositionings through the HTTP API, judged against
the simulator's truth.

The app runs in this process on a real uvicorn server on loopback (a fresh temporary data
dir, no viser), so the benchmark talks to it as a LIMS does (register, place, acquire,
``POST …/reposition``, follow the job's events) and can still read the simulator's ground
truth (``app.state.ctx.rig.sim``), which no API exposes. Each round: home the hexapod
(``POST /api/v1/robot/home``), put the sample back near the reference
pose (seeded), start a repositioning with the paper's defaults or, in a seeded fraction of
the rounds, deliberately bad parameters, and follow the job to its end.

A round is **lost** when its job does not end within the timeout, when its stored state
disagrees with what its events said, or when the request failed other than by refusing the
parameters (422); **false-converged** when it ended ``converged`` with a true error norm
above ``FALSE_SUCCESS_FACTOR`` x its tolerances. Memory: the process's RSS after the warm-up
rounds against the end. The rules are in ``server.bench.verdict``, the report in
``server.bench.report``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from scipy.spatial.transform import Rotation

from server.bench.live import (
    ROLES,
    TERMINAL,
    ApiError,
    LiveApp,
    expect,
    follow_job,
    live_app,
    machine_info,
    problem_detail,
    rss_mb,
)
from server.bench.report import summarize
from server.bench.verdict import (
    BAD_KINDS,
    RoundPlan,
    SoakRow,
    classify,
    event_store_mismatch,
    plan_rounds,
)
from server.geometry.transforms import FloatArray, pose_error

#: Where the reference is taken (t mm, θu deg): the API tests' pose, the fly well in view.
REFERENCE_POSE = (4.0, 4.5, 1.0, 0.0, 0.0, 10.0)
#: How long the rig may stay claimed after a job's terminal event (the worker releases it).
RIG_FREE_TIMEOUT_S = 30.0


def draw_placement(
    rng: np.random.Generator, *, max_offset_mm: float, max_rotation_deg: float
) -> FloatArray:
    """A pose near ``REFERENCE_POSE``: translation within ±max_offset_mm in x, y (a quarter of
    it in depth, the shallow axis), a turn about a random axis of up to max_rotation_deg."""
    ref = np.asarray(REFERENCE_POSE)
    t = ref[:3] + rng.uniform(-1.0, 1.0, 3) * max_offset_mm * np.array([1.0, 1.0, 0.25])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    turn = Rotation.from_rotvec(np.deg2rad(rng.uniform(0.0, max_rotation_deg)) * axis)
    R = turn * Rotation.from_rotvec(np.deg2rad(ref[3:]))
    return np.concatenate([t, np.rad2deg(R.as_rotvec())])


class SoakError(RuntimeError):
    """A round could not be set up (not a verdict on the servo)."""


class RigHeldError(SoakError):
    """The rig stays claimed: no later round can run either."""


def placement_body(pose: FloatArray | Sequence[float]) -> dict[str, Any]:
    return {
        "translation_mm": list(map(float, pose[:3])),
        "rotation_deg": list(map(float, pose[3:])),
    }


# -- one round ----------------------------------------------------------------------------
@dataclasses.dataclass
class _Session:
    clients: dict[str, httpx.Client]
    rig: Any
    """The app's ``Rig`` (its ``sim`` holds the truth)."""
    biopsy_id: int
    T_ref_true: FloatArray
    job_timeout_s: float
    max_offset_mm: float
    max_rotation_deg: float
    min_margin_mm: float


def prepare_reference(live: LiveApp, clients: dict[str, httpx.Client]) -> tuple[int, FloatArray]:
    """LIMS: a patient and a sample; operator: the sample at ``REFERENCE_POSE`` and the
    reference biopsy. Returns its id and the sample's TRUE pose when it was acquired."""
    lims, operator = clients["lims"], clients["operator"]
    patient = expect(lims.post("/api/v1/patients", json={"external_id": "SOAK-0001"}), 201)
    sample = expect(
        lims.post(
            f"/api/v1/patients/{patient['id']}/samples",
            json={"label": "fly, soak", "kind": "insect"},
        ),
        201,
    )
    expect(operator.post("/api/v1/sim/placement", json=placement_body(REFERENCE_POSE)), 200)
    biopsy = expect(operator.post(f"/api/v1/samples/{sample['id']}/biopsies"), 201)
    return int(biopsy["id"]), live.app.state.ctx.rig.sim.true_T_oct_sample()


def _home(s: _Session) -> str | None:
    """Clear a fault left by the last job and home the hexapod, through the API as an
    operator would (waiting while the last job's worker still holds the rig), so that the
    placements do not random-walk the hexapod into its limits. Returns the fault cleared."""
    deadline = time.monotonic() + RIG_FREE_TIMEOUT_S
    operator = s.clients["operator"]
    fault = expect(s.clients["viewer"].get("/api/v1/devices"), 200)["hexapod"]["fault"]
    if fault is not None:
        expect(operator.post("/api/v1/robot/clear-fault"), 200)
    while True:
        r = operator.post("/api/v1/robot/home")
        if r.status_code != 409:
            expect(r, 200)
            return fault
        if time.monotonic() > deadline:
            raise RigHeldError(f"the rig stayed busy {RIG_FREE_TIMEOUT_S:.0f} s: {r.text}")
        time.sleep(0.05)


def _place(s: _Session, rng: np.random.Generator) -> tuple[FloatArray, int]:
    """Put the sample back near the reference, redrawing (and, every 10 tries, narrowing)
    what the API refuses as out of view or leaves under ``min_margin_mm`` from its border."""
    for tries in range(1, 51):
        scale = 0.7 ** ((tries - 1) // 10)
        pose = draw_placement(
            rng,
            max_offset_mm=s.max_offset_mm * scale,
            max_rotation_deg=s.max_rotation_deg * scale,
        )
        r = s.clients["operator"].post("/api/v1/sim/placement", json=placement_body(pose))
        if r.status_code == 200 and r.json()["visible_margin_mm"] >= s.min_margin_mm:
            return pose, tries
        if r.status_code not in (200, 422):
            raise SoakError(f"the placement answered {r.status_code}: {problem_detail(r)}")
    raise SoakError("no placement in view after 50 tries")


def _seconds(job: dict[str, Any]) -> float | None:
    if not job.get("started_at") or not job.get("ended_at"):
        return None
    started = dt.datetime.fromisoformat(job["started_at"])
    return (dt.datetime.fromisoformat(job["ended_at"]) - started).total_seconds()


def _stored(viewer: httpx.Client, job_id: int, *, settle_s: float) -> dict[str, Any]:
    """The stored job; waits up to ``settle_s`` for a terminal state (a store that records
    after it publishes may lag its event by a moment)."""
    deadline = time.monotonic() + settle_s
    while True:
        job = expect(viewer.get(f"/api/v1/jobs/{job_id}"), 200)
        if job["state"] in TERMINAL or time.monotonic() > deadline:
            return job
        time.sleep(0.1)


def run_round(s: _Session, plan: RoundPlan, rng: np.random.Generator) -> SoakRow:
    """One repositioning as a LIMS would do it, with the simulator's verdict."""
    row = SoakRow(round=plan.round, kind=plan.kind, body=plan.body)
    sim = s.rig.sim
    row.fault_before = _home(s)
    pose, row.placement_tries = _place(s, rng)
    row.placement = pose.tolist()
    row.initial_true_error = pose_error(s.T_ref_true, sim.true_T_oct_sample()).tolist()
    t0 = time.perf_counter()
    r = s.clients["lims"].post(f"/api/v1/biopsies/{s.biopsy_id}/reposition", json=plan.body)
    row.http_status = r.status_code
    if r.status_code != 202:
        row.reason = problem_detail(r)
        return row
    job = r.json()
    row.job_id = int(job["id"])
    followed = follow_job(s.clients["viewer"], row.job_id, deadline=t0 + s.job_timeout_s)
    row.wall_s = time.perf_counter() - t0
    row.event_state = followed.terminal["state"] if followed.terminal else None
    row.event_iterations = len(followed.iterations)
    job = _stored(s.clients["viewer"], row.job_id, settle_s=10.0 if followed.terminal else 0.0)
    row.true_error = pose_error(s.T_ref_true, sim.true_T_oct_sample()).tolist()
    row.state, row.reason, row.iterations = job["state"], job["reason"], job["iteration"]
    row.feature_error = job["error"]
    row.tol_t_mm, row.tol_r_deg = job["params"].get("tol_t_mm"), job["params"].get("tol_r_deg")
    row.job_s = _seconds(job)
    row.mismatch = event_store_mismatch(followed, job, s.job_timeout_s)
    if job["state"] not in TERMINAL:  # lost: stop it so that the next round can run
        with contextlib.suppress(httpx.HTTPError):
            s.clients["lims"].post(f"/api/v1/jobs/{row.job_id}/stop")
    return row


# -- the soak -----------------------------------------------------------------------------
def run_soak(
    *,
    rounds: int = 100,
    seed: int = 0,
    bad_fraction: float = 0.2,
    preset: str = "quarter",
    bad_kinds: Sequence[str] = tuple(BAD_KINDS),
    warmup: int | None = None,
    max_growth_mb: float = 100.0,
    job_timeout_s: float = 300.0,
    max_offset_mm: float = 2.5,
    max_rotation_deg: float = 15.0,
    min_margin_mm: float = 0.2,
    progress: Callable[[SoakRow], None] | None = None,
) -> dict[str, Any]:
    """``rounds`` repositionings against a fresh app; returns the JSON document (``ok`` is
    False when a job was lost or falsely converged, or the memory grew over the bound)."""
    if rounds < 1:
        raise ValueError("a soak needs at least one round")
    unknown = sorted(set(bad_kinds) - set(BAD_KINDS))
    if unknown:
        raise ValueError(f"unknown bad kinds {unknown}; choose from {', '.join(BAD_KINDS)}")
    warmup = min(rounds, max(1, rounds // 10)) if warmup is None else max(1, min(warmup, rounds))
    plans = plan_rounds(rounds=rounds, seed=seed, bad_fraction=bad_fraction, bad_kinds=bad_kinds)
    t0, rss_start = time.perf_counter(), rss_mb()
    rows: list[SoakRow] = []
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="octservo-soak-")))
        live = stack.enter_context(live_app(tmp / "data", preset=preset, seed=seed))
        clients = {role: stack.enter_context(live.client(role)) for role in ROLES}
        biopsy_id, T_ref_true = prepare_reference(live, clients)
        session = _Session(
            clients=clients,
            rig=live.app.state.ctx.rig,
            biopsy_id=biopsy_id,
            T_ref_true=T_ref_true,
            job_timeout_s=job_timeout_s,
            max_offset_mm=max_offset_mm,
            max_rotation_deg=max_rotation_deg,
            min_margin_mm=min_margin_mm,
        )
        rig = _rig_info(live, clients["viewer"])
        _run_rounds(session, plans, rows=rows, seed=seed, progress=progress)
    doc = summarize(rows, warmup=warmup, max_growth_mb=max_growth_mb, rss_start_mb=rss_start)
    return {
        "rounds": rounds,
        "preset": preset,
        "seed": seed,
        "bad_fraction": bad_fraction,
        "bad_kinds": list(bad_kinds),
        "warmup_rounds": warmup,
        **doc,
        "wall_s": time.perf_counter() - t0,
        "rig": rig,
        "machine": machine_info(),
        "jobs": [r.to_json() for r in rows],
    }


def _run_rounds(
    session: _Session,
    plans: Sequence[RoundPlan],
    *,
    rows: list[SoakRow],
    seed: int,
    progress: Callable[[SoakRow], None] | None,
) -> None:
    """Each planned round run and classified into ``rows``: one that cannot run is a row with
    its reason, and after a held rig (``RigHeldError``) the rest are not run."""
    aborted: str | None = None
    for plan in plans:
        if aborted is not None:
            row = SoakRow(round=plan.round, kind=plan.kind, body=plan.body)
            row.mismatch = f"not run: {aborted}"
        else:
            try:
                row = run_round(session, plan, np.random.default_rng([seed, 2, plan.round]))
            except (SoakError, ApiError, httpx.HTTPError) as exc:
                row = SoakRow(round=plan.round, kind=plan.kind, body=plan.body)
                row.mismatch = f"the round could not run: {exc}"
                if isinstance(exc, RigHeldError):
                    aborted = str(exc)
        row.rss_mb = rss_mb()
        row.verdict, row.why = classify(row)
        rows.append(row)
        if progress is not None:
            progress(row)


def _rig_info(live: LiveApp, viewer: httpx.Client) -> dict[str, Any]:
    settings = live.app.state.settings
    devices = expect(viewer.get("/api/v1/devices"), 200)
    ce = settings.calibration_error
    return {
        "simulated": devices["hexapod"]["simulated"],
        "scanner": devices["scanner"]["name"],
        "hexapod": devices["hexapod"]["name"],
        "grid": devices["grid"],
        "sample": devices["sample"],
        "seed": settings.seed,
        "calibration_error": {"rotation_deg": ce.rotation_deg, "translation_mm": ce.translation_mm},
        "reference_pose": list(REFERENCE_POSE),
    }
