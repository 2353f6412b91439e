"""A job event on the wire: serialised once for all the streams that send it, frame and all,
with the bytes FastAPI's SSE encoder would have sent (non-finite numbers as null)."""

from __future__ import annotations

import json
import math

from fastapi.sse import format_sse_event

from server.services.events import JobEvent


def test_an_event_is_serialised_once_and_reads_back_as_its_data() -> None:
    data = {
        "job_id": 3,
        "iteration": 7,
        "error": [0.1, -2.5e-7, math.nan],
        "timings_s": {"acquire": 0.25, "move": math.inf},
        "rig_time_s": None,
        "note": "é",
    }
    ev = JobEvent(id=10, event="iteration", data=data)
    assert ev.wire_frame is ev.wire_frame  # one frame for every client: encoded once
    wire = ev.wire_frame
    assert wire == format_sse_event(data_str=ev.wire_data, event="iteration", id="10")
    lines = wire.decode().split("\n")
    assert "event: iteration" in lines and "id: 10" in lines
    (payload,) = [line.removeprefix("data: ") for line in lines if line.startswith("data: ")]
    got = json.loads(payload)
    assert got == {
        **data,
        "error": [0.1, -2.5e-7, None],
        "timings_s": {"acquire": 0.25, "move": None},
    }
