"""The stops' audit journal (``server/store/stop_journal.py``, issue 27): an entry is on disk
when ``keep`` returns (one ``O_DSYNC`` write to a file made whole beforehand), a process that
dies right after still leaves it to the next start's replay, a torn slot is skipped, a live
server's journal is not replayed by another, a full one is followed by a new one."""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import sqlalchemy as sa

from server.store import open_database
from server.store import stop_journal as sj
from server.store.db import Database
from server.store.models import AuditEvent
from server.store.pending import (
    AUDIT_DIR,
    audit_entry,
    keep_stop_audit,
    kept_audits,
    replay_pending_audits,
)

ROOT = Path(__file__).resolve().parents[2]


def _entry(i: int = 0, *, detail: str = "halted") -> dict[str, object]:
    return audit_entry(
        actor=f"op-{i}", action="robot.stop", target="rig/0", detail={"m": detail}, rig_id=None
    )


@pytest.fixture
def db(tmp_path: Path) -> Iterator[Database]:
    database = open_database(tmp_path / "data")
    yield database
    database.close()


def _stops(db: Database) -> list[str]:
    with db.session() as s:
        return list(s.scalars(sa.select(AuditEvent.actor).where(AuditEvent.action == "robot.stop")))


def test_a_kept_entry_is_written_with_o_dsync_to_a_file_made_beforehand(tmp_path: Path) -> None:
    journal = sj.StopJournal(tmp_path, folder=AUDIT_DIR)
    try:
        (path,) = (tmp_path / AUDIT_DIR).glob(sj.JOURNAL_GLOB)
        assert path.stat().st_size == sj.SLOTS * sj.SLOT_BYTES  # no growth on a stop's path
        assert fcntl.fcntl(journal._now.fd, fcntl.F_GETFL) & os.O_DSYNC
        slot = journal.keep(_entry(1))
        assert slot is not None
        assert [s for s, _ in sj.read_journal(path)] == [sj.KEPT]
        assert path.stat().st_size == sj.SLOTS * sj.SLOT_BYTES
        journal.written(slot)
        assert [(s, e["actor"]) for s, e in sj.read_journal(path)] == [(sj.WRITTEN, "op-1")]
    finally:
        journal.close()
    assert not path.exists()  # every entry was in the database


_DIES_AFTER_KEEP = """
import os, sys
from pathlib import Path
from server.store import stop_journal as sj
from server.store.pending import AUDIT_DIR, audit_entry, keep_stop_audit
data = Path(sys.argv[1])
sj.attach(data, sj.StopJournal(data, folder=AUDIT_DIR))
entry = audit_entry(actor="op-k", action="robot.stop", target="rig/0", detail={}, rig_id=None)
assert keep_stop_audit(data, entry) is not None
os._exit(0)  # as a SIGKILL right after the answer: nothing closed, nothing flushed
"""


def test_a_process_that_dies_after_keeping_leaves_the_entry_to_the_next_start(
    db: Database, tmp_path: Path
) -> None:
    data = tmp_path / "data"
    subprocess.run([sys.executable, "-c", _DIES_AFTER_KEEP, str(data)], cwd=ROOT, check=True)
    assert kept_audits(data) == 1
    with db.session() as s:
        assert replay_pending_audits(s, data) == 1
    assert _stops(db) == ["op-k"]
    assert kept_audits(data) == 0
    assert not list((data / AUDIT_DIR).glob(sj.JOURNAL_GLOB))  # replayed and removed
    with db.session() as s:
        assert replay_pending_audits(s, data) == 0


def test_a_torn_slot_is_skipped_and_the_others_replayed(db: Database, tmp_path: Path) -> None:
    data = tmp_path / "data"
    journal = sj.StopJournal(data, folder=AUDIT_DIR)
    for i in range(3):
        journal.keep(_entry(i))
    (path,) = (data / AUDIT_DIR).glob(sj.JOURNAL_GLOB)
    os.pwrite(journal._now.fd, b"X", sj.SLOT_BYTES + 20)  # slot 1's JSON torn by a crash
    journal._now.close(remove=False)  # as the process's end: left for the next start
    with db.session() as s:
        assert replay_pending_audits(s, data) == 2
    assert sorted(_stops(db)) == ["op-0", "op-2"]
    assert not path.exists()


def test_a_live_servers_journal_is_left_to_it(db: Database, tmp_path: Path) -> None:
    data = tmp_path / "data"
    journal = sj.StopJournal(data, folder=AUDIT_DIR)
    try:
        journal.keep(_entry(1))
        with db.session() as s:  # another server's start on the same data dir
            assert replay_pending_audits(s, data) == 0
        assert len(list((data / AUDIT_DIR).glob(sj.JOURNAL_GLOB))) == 1
        assert journal.pending() == 1
    finally:
        journal._now.close(remove=False)
    with db.session() as s:  # once it is gone, the next start has it
        assert replay_pending_audits(s, data) == 1


def test_a_full_journal_is_followed_by_a_new_one_and_removed_once_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sj, "SLOTS", 2)
    journal = sj.StopJournal(tmp_path, folder=AUDIT_DIR)
    try:
        slots = [journal.keep(_entry(i)) for i in range(3)]
        assert all(s is not None for s in slots)
        assert len(list((tmp_path / AUDIT_DIR).glob(sj.JOURNAL_GLOB))) == 2
        assert kept_audits(tmp_path) == 3
        for s in slots[:2]:
            assert s is not None
            journal.written(s)
        assert len(list((tmp_path / AUDIT_DIR).glob(sj.JOURNAL_GLOB))) == 1
        assert kept_audits(tmp_path) == 1
    finally:
        journal.close()


def test_an_entry_larger_than_a_slot_takes_a_file_of_its_own(db: Database, tmp_path: Path) -> None:
    data = tmp_path / "data"
    journal = sj.StopJournal(data, folder=AUDIT_DIR)
    sj.attach(data, journal)
    try:
        written = keep_stop_audit(data, _entry(1, detail="x" * sj.SLOT_BYTES))
        assert written is not None
        assert len(list((data / AUDIT_DIR).glob("audit-*.json"))) == 1
        assert journal.pending() == 0
        assert keep_stop_audit(data, _entry(2)) is not None
        assert journal.pending() == 1
        assert kept_audits(data) == 2
        written()
        assert kept_audits(data) == 1
    finally:
        sj.attach(data, None)
        journal._now.close(remove=False)
    with db.session() as s:
        assert replay_pending_audits(s, data) == 1
    assert _stops(db) == ["op-2"]


def test_a_full_journal_whose_successor_cannot_be_made_leaves_the_stop_to_a_file(
    db: Database, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = tmp_path / "data"
    monkeypatch.setattr(sj, "SLOTS", 1)
    journal = sj.StopJournal(data, folder=AUDIT_DIR)
    sj.attach(data, journal)
    try:
        assert keep_stop_audit(data, _entry(1)) is not None

        def refused(self: object, folder: Path) -> None:
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(sj._Journal, "__init__", refused)
        for i in (2, 3):  # each kept in a file of its own; the full journal kept once
            assert keep_stop_audit(data, _entry(i)) is not None
        assert journal._full == [] and kept_audits(data) == 3
    finally:
        sj.attach(data, None)
        journal._now.close(remove=False)
    with db.session() as s:
        assert replay_pending_audits(s, data) == 3
