"""The index of runs and moves as a lab uses it: filters that find what was asked and nothing
else, a run cut by a crash closed as interrupted at the next start, runs of the folder-only
days indexed once, a database from a newer console refused, saying so, and one from the last
version migrated; the audit log indexed as it grows."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from backend.runtime.audit import AuditLog
from backend.runtime.store import (
    FILENAME,
    MIGRATIONS,
    AuditQuery,
    MoveQuery,
    RunQuery,
    Store,
    StoreError,
)


def _move(i: int, target_um: float, settle_s: float | None, status: str = "settled") -> dict:
    metrics = None if settle_s is None else {"settle_s": settle_s, "final_error_nm": 3.0}
    return {
        "move_id": f"{i:04d}-abc",
        "axis": "x" if i % 2 else "y",
        "status": status,
        "target_um": target_um,
        "start_um": 100.0,
        "client": "script",
        "reason": None,
        "metrics": metrics,
    }


def test_moves_are_found_by_target_outcome_settle_time_axis_and_time(tmp_path: Path) -> None:
    store = Store(tmp_path)
    day = 1_800_000_000.0
    for i in range(200):
        target = 400.0 if i % 4 == 0 else 50.0 + i
        settle = 0.1 + (i % 10) * 0.05
        store.move_finished(_move(i, target, settle), received_wall=day + i)
    store.move_finished(_move(500, 400.0, None, "stopped"), received_wall=day + 500)
    slow_to_400 = store.moves(
        MoveQuery(target_min_um=399.5, target_max_um=400.5, settle_min_s=0.3, since_wall=day)
    )
    expected = [i for i in range(200) if i % 4 == 0 and 0.1 + (i % 10) * 0.05 >= 0.3 - 1e-12]
    assert [int(m["move_id"][:4]) for m in slow_to_400] == expected
    assert all(m["metrics"]["final_error_nm"] == 3.0 for m in slow_to_400)
    assert [m["status"] for m in store.moves(MoveQuery(status="stopped"))] == ["stopped"]
    assert {m["axis"] for m in store.moves(MoveQuery(axis="y", limit=1000))} == {"y"}
    page = store.moves(MoveQuery(limit=10, offset=20))
    assert [int(m["move_id"][:4]) for m in page] == list(range(20, 30))
    assert store.moves(MoveQuery(since_wall=day + 199, until_wall=day + 200))[0]["move_id"] == (
        "0199-abc"
    )


def test_a_run_left_recording_by_a_killed_server_is_interrupted_at_the_next_start(
    tmp_path: Path,
) -> None:
    first = Store(tmp_path)
    run = {
        "run_id": "20261217-090000-001",
        "axis": "x",
        "started_wall": 1.8e9,
        "started_stage_s": 1.0,
        "first_seq": 5,
        "samples": 0,
    }
    first.run_started(run)
    first.run_written(run["run_id"], 1234)
    assert first.runs(RunQuery())[0]["status"] == "recording"
    second = Store(tmp_path)  # the next start; the first was never closed
    assert second.interrupted_at_open == 1
    (row,) = second.runs(RunQuery())
    assert (row["status"], row["samples"], row["ended_wall"]) == ("interrupted", 1234, None)
    assert second.runs(RunQuery(status="recording")) == []


def test_runs_recorded_before_the_index_are_indexed_once_with_nothing_lost(
    tmp_path: Path,
) -> None:
    for k, ended in enumerate((1.8e9 + 10, None)):
        folder = tmp_path / "runs" / f"20261201-12000{k}-00{k + 1}"
        folder.mkdir(parents=True)
        meta = {
            "run_id": folder.name,
            "axis": "x",
            "started_wall": 1.8e9 + k,
            "ended_wall": ended,
            "samples": 900,
        }
        (folder / "meta.json").write_text(json.dumps(meta))
    store = Store(tmp_path)
    assert store.imported_at_open == 2
    assert [(r["status"], r["samples"]) for r in store.runs(RunQuery())] == [
        ("complete", 900),
        ("interrupted", 900),
    ]
    again = Store(tmp_path)
    assert again.imported_at_open == 0 and len(again.runs(RunQuery())) == 2


def test_a_database_from_a_newer_console_is_refused_naming_its_version(tmp_path: Path) -> None:
    db = sqlite3.connect(tmp_path / FILENAME)
    db.execute("PRAGMA user_version = 99")
    db.close()
    with pytest.raises(StoreError, match="schema version 99, newer than this console's"):
        Store(tmp_path)


def test_the_index_is_in_wal_mode_and_versioned(tmp_path: Path) -> None:
    Store(tmp_path)
    db = sqlite3.connect(tmp_path / FILENAME)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert db.execute("PRAGMA user_version").fetchone()[0] >= 1


def test_a_version_1_index_is_migrated_with_its_rows_kept(tmp_path: Path) -> None:
    """A database the previous version wrote (schema 1) gains the audit table and the
    telemetry's size per run, and keeps its runs and moves."""
    db = sqlite3.connect(tmp_path / FILENAME)
    db.executescript(MIGRATIONS[0])
    db.execute(
        "INSERT INTO runs (run_id, axis, status, started_wall, samples)"
        " VALUES ('20261201-120000-001', 'x', 'complete', 1.8e9, 77)"
    )
    db.execute("PRAGMA user_version = 1")
    db.commit()
    db.close()
    store = Store(tmp_path)
    (run,) = store.runs(RunQuery())
    assert (run["samples"], run["bytes"], run["dropped_wall"]) == (77, 0, None)
    assert store.audit(AuditQuery()) == []
    version = sqlite3.connect(tmp_path / FILENAME).execute("PRAGMA user_version").fetchone()[0]
    assert version == len(MIGRATIONS)


def test_the_audit_log_is_indexed_once_and_a_half_written_line_waits(tmp_path: Path) -> None:
    log = AuditLog(tmp_path / "audit.jsonl")
    store = Store(tmp_path)
    for i in range(5):
        log.record("alice" if i % 2 else "bob", "move", "accepted", axis="x", target_um=i * 10.0)
    log.record("carol", "stop", "accepted", axis="all")
    assert store.import_audit(log.path) == 6
    assert store.import_audit(log.path) == 0  # nothing new: nothing twice
    with log.path.open("a", encoding="utf-8") as f:
        f.write('{"time": 1.0, "client": "dave", "comm')  # the writer is mid-line
    assert store.import_audit(log.path) == 0
    stops = store.audit(AuditQuery(command="stop"))
    assert [(e["client"], e["axis"]) for e in stops] == [("carol", "all")]
    alice = store.audit(AuditQuery(client="alice"))
    assert [e["target_um"] for e in alice] == [10.0, 30.0]
    assert len(store.audit(AuditQuery(limit=2, offset=4))) == 2
    log.close()


def _runs_with_moves(store: Store) -> None:
    """Three runs: r1 a slow move to 400 um, r2 a fast one to 400 um, r3 a failed one to 50."""
    for k, (target, settle, status) in enumerate(
        ((400.0, 0.45, "settled"), (400.0, 0.2, "settled"), (50.0, None, "failed"))
    ):
        run_id = f"20261217-10000{k}-00{k + 1}"
        store.run_started(
            {
                "run_id": run_id,
                "axis": "x",
                "started_wall": 1.8e9 + 10 * k,
                "started_stage_s": 0.0,
                "first_seq": 0,
                "samples": 0,
            }
        )
        store.move_finished(_move(k * 2 + 1, target, settle, status), 1.8e9 + 10 * k, run_id)


def check_runs_found_by_their_moves(store: Store) -> None:
    _runs_with_moves(store)

    def ids(**asked: object) -> list[str]:
        return [r["run_id"][-3:] for r in store.runs(RunQuery(**asked))]  # type: ignore[arg-type]

    assert ids() == ["001", "002", "003"]
    assert ids(target_min_um=399.0, target_max_um=401.0, settle_min_s=0.3) == ["001"]
    assert ids(target_min_um=399.0, target_max_um=401.0) == ["001", "002"]
    assert ids(outcome="failed") == ["003"]
    assert ids(outcome="failed", target_min_um=399.0) == []
    assert ids(settle_max_s=0.3, since_wall=1.8e9 + 5) == ["002"]
    assert [m["run_id"][-3:] for m in store.moves(MoveQuery())] == ["001", "002", "003"]


def test_runs_are_found_by_the_moves_they_recorded(tmp_path: Path) -> None:
    check_runs_found_by_their_moves(Store(tmp_path))
