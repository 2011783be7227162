"""The index in PostgreSQL, as a lab with several consoles keeps it: a real server (Debian's
package, started by the test), one schema for all consoles, each row naming its console and axis,
each console seeing its own; the same filters, crash recovery and audit index as in SQLite."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import psycopg
import pytest

from backend.runtime.audit import AuditLog
from backend.runtime.recorder import Recorder, Retention
from backend.runtime.store import MoveQuery, RunQuery, Store, StoreError
from tests.runtime.test_store import _move


@pytest.fixture
def opened() -> Iterator[Callable[..., Store]]:
    """Store(...), each closed at the end of the test."""
    stores: list[Store] = []

    def open_store(*args: Any, **kwargs: Any) -> Store:
        stores.append(Store(*args, **kwargs))
        return stores[-1]

    yield open_store
    for store in stores:
        store.close()


def test_two_consoles_share_one_schema_and_each_sees_its_own_rows(
    postgres_db: str, tmp_path: Path, opened: Callable[..., Store]
) -> None:
    lab = opened(tmp_path / "a", postgres_db, console="bench-1")
    other = opened(tmp_path / "b", postgres_db, console="bench-2")
    day = 1_800_000_000.0
    for i in range(60):
        lab.move_finished(_move(i, 400.0 if i % 3 == 0 else 120.0, 0.1 + i * 0.01), day + i)
    other.move_finished(_move(1, 400.0, 0.9), day)
    slow = lab.moves(MoveQuery(target_min_um=399.5, target_max_um=400.5, settle_min_s=0.3))
    assert [int(m["move_id"][:4]) for m in slow] == [i for i in range(60) if i % 3 == 0 and i >= 20]
    assert [m["settle_s"] for m in other.moves(MoveQuery())] == [0.9]
    page = lab.moves(MoveQuery(limit=10, offset=25))
    assert [int(m["move_id"][:4]) for m in page] == list(range(25, 35))
    assert lab.counts() == {"runs": 0, "moves": 60}
    # In the database, every row says whose it is.
    with psycopg.connect(postgres_db) as db:
        rows = db.execute("SELECT console, axis, count(*) FROM moves GROUP BY 1, 2 ORDER BY 1, 2")
        assert rows.fetchall() == [("bench-1", "x", 30), ("bench-1", "y", 30), ("bench-2", "x", 1)]


def test_a_run_left_recording_is_interrupted_at_the_next_start_of_that_console_only(
    postgres_db: str, tmp_path: Path, opened: Callable[..., Store]
) -> None:
    for console in ("bench-1", "bench-2"):
        opened(tmp_path / console, postgres_db, console=console).run_started(
            {
                "run_id": "20261217-090000-001",
                "axis": "x",
                "started_wall": 1.8e9,
                "started_stage_s": 0.0,
                "first_seq": 0,
                "samples": 0,
            }
        )
    again = opened(tmp_path / "bench-1", postgres_db, console="bench-1")
    assert again.interrupted_at_open == 1
    assert [r["status"] for r in again.runs(RunQuery())] == ["interrupted"]
    # The same run id, another console: still recording (that console was not restarted).
    with psycopg.connect(postgres_db) as db:
        rows = db.execute("SELECT console, status FROM runs ORDER BY console").fetchall()
    assert rows == [("bench-1", "interrupted"), ("bench-2", "recording")]


def test_the_recorder_on_postgres_indexes_the_audit_log_and_applies_retention(
    postgres_db: str, tmp_path: Path, opened: Callable[..., Store]
) -> None:
    from tests.runtime.test_runfiles import _recorded

    log = AuditLog(tmp_path / "audit.jsonl")
    recorder = Recorder(tmp_path, Retention(), store=_spec(postgres_db, "bench-3"))
    try:
        log.record("alice", "stop", "accepted", axis="all")
        recorder._pass()
        assert [(e["client"], e["axis"]) for e in recorder.audit()] == [("alice", "all")]
        now = time.time()
        runs = [f"20261217-12000{k}-00{k}" for k in range(3)]
        sizes = [_recorded(recorder, run, now - 10 + k, 3000) for k, run in enumerate(runs)]
        recorder.set_retention(Retention(max_bytes=sizes[2]))
        assert recorder.apply_retention() == runs[:2]
        assert [r["bytes"] for r in recorder.runs()] == [0, 0, sizes[2]]
    finally:
        recorder.close()
        log.close()


def test_a_store_that_cannot_be_reached_or_is_newer_is_refused_naming_it(
    postgres_db: str, tmp_path: Path, opened: Callable[..., Store]
) -> None:
    with pytest.raises(StoreError, match=r"127\.0\.0\.1"):
        opened(tmp_path, "postgresql://piezo:secret@127.0.0.1:1/none", console="c")
    try:
        opened(tmp_path, "postgresql://piezo:secret@127.0.0.1:1/none", console="c")
    except StoreError as exc:
        assert "secret" not in str(exc)  # the password is not printed
    opened(tmp_path, postgres_db, console="c")
    with psycopg.connect(postgres_db, autocommit=True) as db:
        db.execute("INSERT INTO piezo_schema (version) VALUES (99)")
    with pytest.raises(StoreError, match="schema version 99, newer than this console's"):
        opened(tmp_path, postgres_db, console="c")
    with pytest.raises(StoreError, match="only postgresql://"):
        opened(tmp_path, "mysql://x@y/z")


def _spec(url: str, console: str):
    from backend.runtime.store import StoreSpec

    return StoreSpec(url, console)


def test_runs_are_found_by_the_moves_they_recorded_in_postgres_too(
    postgres_db: str, tmp_path: Path, opened: Callable[..., Store]
) -> None:
    from tests.runtime.test_store import check_runs_found_by_their_moves

    other = opened(tmp_path / "b", postgres_db, console="bench-2")
    other.move_finished(_move(9, 400.0, 0.9), 1.8e9, "20261217-100000-001")  # same run id
    mine = opened(tmp_path / "a", postgres_db, console="bench-1")
    check_runs_found_by_their_moves(mine)
    assert mine.runs(RunQuery(settle_min_s=0.8)) == []  # that slow move is bench-2's
