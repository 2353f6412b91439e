"""Following a job's events from Python (issue 26): ``examples/octservo_sse.py`` streams
``/jobs/{id}/events`` of a real ``octservo serve`` with httpx and hands over each event as
the server sends it, not when the job ends (a generated client's ``stream_job_events``
reads the response whole); it resumes after ``Last-Event-ID`` and refuses an unknown job in
the server's words."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest
from kits.api_testkit import NEAR_POSE, prepare_reference
from kits.examples_kit import load_example
from kits.served import Served, served

pytestmark = pytest.mark.faults

#: Slow and steady: hundreds of iterations (λΔt = 0.03), so the job runs while it is read.
SLOW = {"strategy": "paper", "control_step_s": 0.01, "max_iterations": 1000, "k_diverging": 100}


@pytest.fixture(scope="module")
def sse() -> ModuleType:
    return load_example("octservo_sse")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with served(Path(tmp_path_factory.mktemp("sse")) / "d") as s:
        yield s


def test_events_arrive_while_the_job_runs(server: Served, sse: ModuleType) -> None:
    ids = prepare_reference(server, external_id="PAT-SSE")
    with server.client("operator") as c:
        place = {"translation_mm": NEAR_POSE[:3], "rotation_deg": NEAR_POSE[3:]}
        assert c.post("/api/v1/sim/placement", json=place).status_code == 200
    with server.client("lims") as lims:
        r = lims.post(f"/api/v1/biopsies/{ids['biopsy']}/reposition", json=SLOW)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        seen: list[object] = []
        states_while_reading: list[str] = []
        for event in sse.follow_job_events(lims, job_id):
            seen.append(event)
            if event.event == "iteration":
                # Each of these arrived while the job still ran: the helper did not wait.
                states_while_reading.append(lims.get(f"/api/v1/jobs/{job_id}").json()["state"])
                if len(states_while_reading) == 3:
                    assert lims.post(f"/api/v1/jobs/{job_id}/stop").status_code == 200
        assert states_while_reading[:3] == ["running"] * 3, states_while_reading
        last = seen[-1]
        assert last.terminal and last.data["state"] == "stopped", last  # type: ignore[attr-defined]
        event_ids = [e.id for e in seen]  # type: ignore[attr-defined]
        assert event_ids == sorted(event_ids) and len(set(event_ids)) == len(event_ids)
        iterations = [e.data["iteration"] for e in seen if e.event == "iteration"]  # type: ignore[attr-defined]
        assert iterations == list(range(len(iterations)))

        # An ended job's stream replays and ends; resumed after an event, it starts after it.
        after = seen[2].id  # type: ignore[attr-defined]
        resumed = list(sse.follow_job_events(lims, job_id, last_event_id=after))
        assert [e.id for e in resumed] == event_ids[3:]

        with pytest.raises(sse.EventStreamError, match="404: there is no"):
            list(sse.follow_job_events(lims, 10**6))


def test_parse_sse_joins_data_lines_and_skips_comments(sse: ModuleType) -> None:
    lines = [": keep-alive", "", "id: 7", "event: state", 'data: {"state":', 'data: "running"}', ""]
    (event,) = sse.parse_sse(lines)
    assert (event.id, event.event, event.data) == (7, "state", {"state": "running"})
    assert not event.terminal
