"""Words more than one layer speaks: a servo job's states, which the loop reaches, the store
keeps (its CHECK constraint lists these strings) and the API answers with. Defined once here,
in the leaf every layer may import (the servo and the store are siblings that import neither).
"""

from __future__ import annotations

import enum

__all__ = ["JobState"]


# A servo job's state; its value is the stored and the answered string. (No docstring: it
# would become the OpenAPI document's description of the enum.)
class JobState(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    CONVERGED = "converged"
    SETTLED = "settled"
    FAILED = "failed"
    STOPPED = "stopped"
    INTERRUPTED = "interrupted"

    @property
    def terminal(self) -> bool:
        """The job has ended; its state never changes again."""
        return self not in (JobState.QUEUED, JobState.RUNNING)

    @property
    def reached(self) -> bool:
        """The sample is back: within tolerance (``converged``), or as close as the method
        can measure, with a 95 % bound (``settled``). Both take the follow-up biopsy."""
        return self in (JobState.CONVERGED, JobState.SETTLED)
