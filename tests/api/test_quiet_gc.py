"""The full collections moved off floods (``server/api/quiet_gc.py``, issue 27): never
automatic while it runs, made when the port is quiet (the first a freeze), put off while it
is busy, at the latest after ``latest_s``; the collector's own thresholds back after. The
pauses it avoids are measured under a real flood (docs/results.md), not here."""

from __future__ import annotations

import gc
import itertools
import time

from kits.faults_kit import wait_for

from server.api.quiet_gc import NEVER, QuietCollector


def test_full_collections_wait_for_a_quiet_port_and_never_come_by_themselves() -> None:
    before = gc.get_threshold()
    busy = True
    counter = itertools.count()

    def accepted() -> int:  # 100 new connections a tick while busy, none after
        return next(counter) * 100 if busy else 0

    quiet = QuietCollector(accepted=accepted, every_s=0.0, latest_s=60.0, tick_s=0.02)
    quiet.start()
    try:
        assert gc.get_threshold() == (*before[:2], NEVER)
        time.sleep(0.3)  # ~15 ticks, each busy: put off (latest_s is far)
        assert quiet.collections == 0
        busy = False
        wait_for("a collection once quiet", lambda: quiet.collections >= 2, timeout_s=10)
    finally:
        quiet.close()
        gc.unfreeze()  # its first one froze this process's objects (serve's: for good)
    assert gc.get_threshold() == before


def test_a_busy_port_puts_a_full_collection_off_only_until_latest_s() -> None:
    counter = itertools.count()
    quiet = QuietCollector(
        accepted=lambda: next(counter) * 1000, every_s=0.0, latest_s=0.1, tick_s=0.02
    )
    quiet.start()
    try:
        wait_for("a collection, busy or not", lambda: quiet.collections >= 1, timeout_s=10)
    finally:
        quiet.close()
        gc.unfreeze()
