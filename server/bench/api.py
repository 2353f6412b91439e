"""``octservo bench api``: does the server stay fast while it is watched?

One repositioning runs on the simulated rig (slow gains, so that it keeps iterating), alone
(baseline phases) and while another process (``server.bench.api_load``) follows it with SSE
clients and polls ``GET /api/v1/jobs/{id}`` at a fixed rate (load phases). Reported: the
requests' latency percentiles, SSE events dropped (gaps in the event ids a client received),
the loop's median period with and without the load, and the server's resident memory (the
bench process: the app runs in it, on a real uvicorn server on loopback; the load runs in its
own process).

The loop's period is the wall time between consecutive iterations (their ``time_s``, the
loop's ``perf_counter``; not the rig clock), of the iterations whose events arrived within a
phase. Phases alternate, ``B L B L … L B`` (``rounds`` load phases, each between two
baseline phases), and each load phase is compared with the mean of the two baselines beside
it: on a shared machine other work comes and goes over a run, and one baseline followed by
one load phase would measure that drift as much as the load. The change reported is the
median over the rounds, with each round's figure beside it (their spread is the measure's
noise). Each load phase is a fresh load process whose SSE clients follow the live events
(they resume from the newest event id, as a console reconnecting would); the CPU it and the
server's event loop spent are reported too, and the servo thread's own CPU per iteration,
so that a slower loop can be told apart: more work in the loop's thread, or waits (for the
GIL, or for a core taken by the load on a small machine).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from server.bench.api_monitor import LoopLag, Monitor, Phase, run_phase
from server.bench.api_report import report_doc
from server.bench.live import HttpStack, LiveApp, expect, live_app
from server.bench.soak import REFERENCE_POSE, placement_body, prepare_reference

#: Where the sample is put back: 1.5 mm and 8° from the reference, so a slow job has far to go.
OFFSET_POSE = (1.5, -1.0, 0.0, 0.0, 0.0, 8.0)
#: λΔt = 0.005: 0.5 % of the error a step (a halving in ~139 steps), so the job keeps going
#: (the paper's strategy: the fast one steps dead-beat whatever the gains). A step that small
#: is within the estimates' scatter, so growing error norms in a row are noise here: 100 of
#: them (as tests/api/test_sse_client.py's slow job), not the default 5, fail the job.
SLOW_GAINS = {
    "strategy": "paper",
    "lambda_t": 0.1,
    "lambda_r": 0.1,
    "control_step_s": 0.05,
    "k_diverging": 100,
}


def _load(
    url: str,
    token: str,
    job_id: int,
    *,
    sse: int,
    rps: float,
    seconds: float,
    after_id: int,
    client: str,
) -> Any:
    cmd = [
        sys.executable, "-m", "server.bench.api_load", "--url", url, "--job-id", str(job_id),
        "--sse-clients", str(sse), "--rps", str(rps), "--duration-s", str(seconds),
        "--after-id", str(after_id), "--client", client,
    ]  # fmt: skip
    proc = subprocess.run(
        cmd, input=token + "\n", capture_output=True, text=True, timeout=seconds + 120
    )
    if proc.returncode != 0:
        raise RuntimeError(f"the load process failed: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout)


def run_bench_api(
    *,
    preset: str = "full",
    sse_clients: int = 20,
    rps: float = 50.0,
    baseline_s: float = 20.0,
    load_s: float = 30.0,
    rounds: int = 3,
    iterations: int = 0,
    seed: int = 0,
    realtime: bool = False,
    client: str = "raw",
    http: HttpStack = "httptools",
    progress: Callable[[str], None] = lambda _m: None,
) -> dict[str, Any]:
    """Run the benchmark; see the module docstring. ``baseline_s`` and ``load_s``: the job
    alone and under the load in all, in ``rounds + 1`` baseline and ``rounds`` load phases.
    ``iterations`` > 0 keeps the job running to that many iterations afterwards and reports
    the RSS growth over them. ``realtime``: the simulated rig takes its scans' and moves' time
    in real time, as a real rig (its loop then waits on the rig, not on the CPU); else it runs
    as fast as the simulator renders, which competes with the load for the cores. ``client``:
    the load's client (``server.bench.api_load``: ``raw`` or ``threads``). ``http``: the
    server's HTTP stack (``live_app``: uvicorn's httptools, or ``serve``'s own)."""
    if rounds < 1:
        raise ValueError("rounds must be at least 1")
    with (
        tempfile.TemporaryDirectory(prefix="octservo-bench-api-") as tmp,
        live_app(
            Path(tmp) / "data", preset=preset, seed=seed, realtime=realtime, http=http
        ) as live,
    ):
        clients = {r: live.client(r) for r in live.tokens}
        try:
            phases, monitor, lag = _watched_job(
                live,
                clients,
                phases=_Phases(
                    sse_clients=sse_clients,
                    rps=rps,
                    base_s=baseline_s / (rounds + 1),
                    load_s=load_s / rounds,
                    rounds=rounds,
                    client=client,
                ),
                iterations=iterations,
                progress=progress,
            )
        finally:
            for c in clients.values():
                c.close()
    return report_doc(
        preset=preset,
        realtime=realtime,
        client=client,
        http=http,
        sse_clients=sse_clients,
        rps=rps,
        phases=phases,
        monitor=monitor,
        lag=lag,
    )


@dataclasses.dataclass(frozen=True)
class _Phases:
    """How the phases run: ``rounds`` load phases of ``load_s`` each (``sse_clients``
    streams, ``rps`` GETs/s by ``client``), each between two baseline phases of ``base_s``."""

    sse_clients: int
    rps: float
    base_s: float
    load_s: float
    rounds: int
    client: str


def _watched_job(
    live: LiveApp,
    clients: dict[str, httpx.Client],
    *,
    phases: _Phases,
    iterations: int,
    progress: Callable[[str], None],
) -> tuple[list[Phase], Monitor, LoopLag]:
    """The slow job started on the sample put back ``OFFSET_POSE`` off its reference, its
    phases run while the monitor follows it (then it runs on to ``iterations``, if any, and
    is stopped): the phases, the monitor and the event loop's lag."""
    biopsy_id, _ = prepare_reference(live, clients)
    operator = clients["operator"]
    pose = np.add(REFERENCE_POSE, OFFSET_POSE)
    expect(operator.post("/api/v1/sim/placement", json=placement_body(pose)), 200)
    body = {**SLOW_GAINS, "max_iterations": max(1000, iterations + 10)}
    r = operator.post(f"/api/v1/biopsies/{biopsy_id}/reposition", json=body)
    job_id = int(expect(r, 202)["id"])
    monitor = Monitor(live.url, live.tokens["viewer"], job_id)
    lag = LoopLag(live.app.state.ctx.events.loop)
    try:
        done = _run_phases(live, monitor, job_id, phases=phases, progress=progress)
        if iterations:
            monitor.wait_iterations(iterations, timeout_s=iterations * 10.0)
        operator.post(f"/api/v1/jobs/{job_id}/stop", json={})
    finally:
        monitor.close()
        lag.close()
    return done, monitor, lag


def _run_phases(
    live: LiveApp,
    monitor: Monitor,
    job_id: int,
    *,
    phases: _Phases,
    progress: Callable[[str], None],
) -> list[Phase]:
    """After a few iterations' warm-up, the phases ``B L B L … L B`` (module docstring), each
    load phase a fresh load process."""
    warm = 5
    monitor.wait_iterations(warm, timeout_s=300)
    done: list[Phase] = []
    token = live.tokens["viewer"]

    def base() -> None:
        time.sleep(phases.base_s)

    def load() -> dict[str, Any]:
        return _load(
            live.url, token, job_id, sse=phases.sse_clients, rps=phases.rps,
            seconds=phases.load_s, after_id=monitor.last_id, client=phases.client,
        )  # fmt: skip

    progress(
        f"warm after {warm} iterations; {phases.rounds} rounds of {phases.base_s:.1f} s alone "
        f"and {phases.load_s:.1f} s under the load, then {phases.base_s:.1f} s alone"
    )
    for i in range(phases.rounds):
        done.append(run_phase("baseline", base))
        progress(f"round {i + 1}: load")
        done.append(run_phase("load", load))
        _still_running(monitor)
    done.append(run_phase("baseline", base))
    _still_running(monitor)
    return done


def _still_running(monitor: Monitor) -> None:
    """The phases measure a running job: one that ended would stream nothing (its clients
    replay it and reconnect), and its figures would be of something else."""
    if monitor.terminal is not None:
        end = monitor.terminal
        raise RuntimeError(
            f"the job ended ({end.get('state')}: {end.get('reason')}) before the bench's "
            "phases did; shorten them (--baseline-s, --load-s)"
        )
