"""The index of what the console recorded: its runs and every finished move with its metrics, in
an SQLite database, one file in the data directory (`console.sqlite3`), so that a lab can ask
"every move to 400 um last week that took longer than 0.3 s" without reading the telemetry.

- WAL mode: readers (the API) never wait for the recorder's writes, nor it for them.
- The schema is versioned (`PRAGMA user_version`): MIGRATIONS[i] takes version i to i + 1, run
  in order at open, each in one transaction, so a database of an older version is brought up
  to date and one of a newer version is refused, saying so.
- Only the recorder's thread writes, and API requests read, each through its own connection;
  the control loop never touches it.
- At open, runs still marked "recording" (a server killed mid-run) are closed as
  "interrupted", and runs recorded before the index existed (a folder with meta.json) are
  indexed once, with nothing lost.

The 1 kHz telemetry stays in each run's folder (backend.runtime.runfiles); the index keeps its
size, and when retention dropped it. The audit log stays a file of JSON lines, written at each
command; the recorder's thread indexes its new lines a few times a second.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

FILENAME = "console.sqlite3"
MIGRATIONS = (
    """
    CREATE TABLE runs (
        run_id TEXT PRIMARY KEY,
        axis TEXT NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('recording', 'complete', 'interrupted')),
        started_wall REAL NOT NULL,
        ended_wall REAL,
        started_stage_s REAL,
        first_seq INTEGER,
        samples INTEGER NOT NULL DEFAULT 0
    );
    CREATE INDEX runs_started ON runs (started_wall);
    CREATE TABLE moves (
        move_id TEXT NOT NULL,
        axis TEXT NOT NULL,
        received_wall REAL NOT NULL,
        status TEXT NOT NULL,
        target_um REAL NOT NULL,
        start_um REAL,
        client TEXT,
        reason TEXT,
        settle_s REAL,
        final_error_nm REAL,
        metrics TEXT,
        PRIMARY KEY (axis, move_id, received_wall)
    );
    CREATE INDEX moves_received ON moves (received_wall);
    CREATE INDEX moves_target ON moves (target_um);
    CREATE INDEX moves_settle ON moves (settle_s);
    """,
    # 2: the audit log indexed, the telemetry's size per run, and what retention dropped.
    """
    ALTER TABLE runs ADD COLUMN bytes INTEGER NOT NULL DEFAULT 0;
    ALTER TABLE runs ADD COLUMN dropped_wall REAL;
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY,
        time REAL NOT NULL,
        client TEXT NOT NULL,
        command TEXT NOT NULL,
        result TEXT NOT NULL,
        details TEXT
    );
    CREATE INDEX audit_time ON audit (time);
    CREATE TABLE imported (source TEXT PRIMARY KEY, offset INTEGER NOT NULL);
    DROP INDEX moves_received;
    CREATE INDEX moves_order ON moves (received_wall, move_id);
    DROP INDEX runs_started;
    CREATE INDEX runs_order ON runs (started_wall, run_id);
    """,
)
AUDIT_FIELDS = ("time", "client", "command", "result")
VERSION = len(MIGRATIONS)
# The most rows one query returns: a page of 1,000 moves is read in about 25 ms on a 2-core VM,
# one of 10,000 took 230 ms (decoding rows into Python, not finding them); ask for more pages.
MAX_PAGE = 1000


class StoreError(RuntimeError):
    """The database cannot be used (newer than this version, or not a database)."""


@dataclass(frozen=True, slots=True)
class RunQuery:
    axis: str | None = None
    status: str | None = None
    since_wall: float | None = None  # started at or after, s since the epoch
    until_wall: float | None = None  # started before
    limit: int = 1000
    offset: int = 0


@dataclass(frozen=True, slots=True)
class MoveQuery:
    axis: str | None = None
    status: str | None = None  # the outcome: settled, stopped, failed, superseded
    since_wall: float | None = None  # received at or after
    until_wall: float | None = None
    target_min_um: float | None = None
    target_max_um: float | None = None
    settle_min_s: float | None = None  # settle_s at or above
    settle_max_s: float | None = None  # settle_s at or below
    limit: int = 100
    offset: int = 0


@dataclass(frozen=True, slots=True)
class AuditQuery:
    client: str | None = None
    command: str | None = None
    since_wall: float | None = None
    until_wall: float | None = None
    limit: int = 100
    offset: int = 0


class Store:
    def __init__(self, data_dir: Path) -> None:
        self.path = data_dir / FILENAME
        self._local = threading.local()
        self._write_lock = threading.RLock()
        db = self._db()
        try:
            db.execute("PRAGMA journal_mode=WAL")
            self._migrate(db)
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: {exc}") from None
        self.interrupted_at_open = self._close_interrupted()
        self.imported_at_open = self._import_folders(data_dir / "runs")

    def _db(self) -> sqlite3.Connection:
        """This thread's connection (sqlite3 connections are not shared between threads)."""
        db: sqlite3.Connection | None = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=10.0, isolation_level=None)
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA synchronous=NORMAL")
            db.execute("PRAGMA busy_timeout=10000")
            self._local.db = db
        return db

    def _migrate(self, db: sqlite3.Connection) -> None:
        version = int(db.execute("PRAGMA user_version").fetchone()[0])
        if version > VERSION:
            raise StoreError(
                f"{self.path} has schema version {version}, newer than this console's "
                f"({VERSION}): a newer version of the console wrote it"
            )
        for target in range(version + 1, VERSION + 1):
            db.execute("BEGIN IMMEDIATE")
            try:
                for statement in _statements(MIGRATIONS[target - 1]):
                    db.execute(statement)
                db.execute(f"PRAGMA user_version = {target}")
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise

    def _write(self, sql: str, params: tuple[Any, ...] | dict[str, Any] = ()) -> None:
        with self._write_lock:
            self._db().execute(sql, params)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """The writes inside, in one transaction: one commit for a recorder pass, not one per
        row. Rolled back, and the error raised, if one fails."""
        with self._write_lock:
            db = self._db()
            if db.in_transaction:  # already inside a batch of this thread
                yield
                return
            db.execute("BEGIN IMMEDIATE")
            try:
                yield
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")

    # --- runs --------------------------------------------------------------------------------
    def _close_interrupted(self) -> int:
        with self._write_lock:
            cur = self._db().execute(
                "UPDATE runs SET status = 'interrupted' WHERE status = 'recording'"
            )
            return cur.rowcount

    def _import_folders(self, runs_dir: Path) -> int:
        """Runs recorded before the index (a folder with meta.json), indexed once."""
        if not runs_dir.is_dir():
            return 0
        known = {row[0] for row in self._db().execute("SELECT run_id FROM runs")}
        count = 0
        for meta in sorted(runs_dir.glob("*/meta.json")):
            if meta.parent.name in known:
                continue
            try:
                info = json.loads(meta.read_text(encoding="utf-8"))
                run_id = str(info["run_id"])
                started = float(info["started_wall"])
            except (OSError, ValueError, KeyError, TypeError):
                continue
            ended = info.get("ended_wall")
            self._write(
                "INSERT OR IGNORE INTO runs (run_id, axis, status, started_wall, ended_wall,"
                " started_stage_s, first_seq, samples) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    run_id,
                    str(info.get("axis", "x")),
                    "complete" if ended else "interrupted",
                    started,
                    ended,
                    info.get("started_stage_s"),
                    info.get("first_seq"),
                    int(info.get("samples", 0)),
                ),
            )
            count += 1
        return count

    def run_started(self, run: dict[str, Any]) -> None:
        self._write(
            "INSERT INTO runs (run_id, axis, status, started_wall, started_stage_s, first_seq,"
            " samples) VALUES (:run_id, :axis, 'recording', :started_wall, :started_stage_s,"
            " :first_seq, :samples)",
            run,
        )

    def run_written(self, run_id: str, samples: int) -> None:
        self._write("UPDATE runs SET samples = ? WHERE run_id = ?", (samples, run_id))

    def run_ended(self, run_id: str, ended_wall: float, samples: int) -> None:
        self._write(
            "UPDATE runs SET status = 'complete', ended_wall = ?, samples = ? WHERE run_id = ?",
            (ended_wall, samples, run_id),
        )

    def runs(self, q: RunQuery) -> list[dict[str, Any]]:
        where, params = _where(
            ("axis = ?", q.axis),
            ("status = ?", q.status),
            ("started_wall >= ?", q.since_wall),
            ("started_wall < ?", q.until_wall),
        )
        rows = self._db().execute(
            _page("runs", where, "started_wall, run_id"),
            (*params, min(q.limit, MAX_PAGE), q.offset),
        )
        return [dict(row) for row in rows]

    # --- moves -------------------------------------------------------------------------------
    def move_finished(self, move: dict[str, Any], received_wall: float) -> None:
        metrics = move.get("metrics") or {}
        self._write(
            "INSERT OR REPLACE INTO moves (move_id, axis, received_wall, status, target_um,"
            " start_um, client, reason, settle_s, final_error_nm, metrics)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                move["move_id"],
                move["axis"],
                received_wall,
                move["status"],
                move["target_um"],
                move.get("start_um"),
                move.get("client"),
                move.get("reason"),
                metrics.get("settle_s"),
                metrics.get("final_error_nm"),
                json.dumps(metrics) if metrics else None,
            ),
        )

    def moves(self, q: MoveQuery) -> list[dict[str, Any]]:
        where, params = _where(
            ("axis = ?", q.axis),
            ("status = ?", q.status),
            ("received_wall >= ?", q.since_wall),
            ("received_wall < ?", q.until_wall),
            ("target_um >= ?", q.target_min_um),
            ("target_um <= ?", q.target_max_um),
            ("settle_s >= ?", q.settle_min_s),
            ("settle_s <= ?", q.settle_max_s),
        )
        rows = self._db().execute(
            _page("moves", where, "received_wall, move_id"),
            (*params, min(q.limit, MAX_PAGE), q.offset),
        )
        out = []
        for row in rows:
            item = dict(row)
            text = item.pop("metrics")
            item["metrics"] = json.loads(text) if text else None
            out.append(item)
        return out

    def run_sealed(self, run_id: str, size: int) -> None:
        self._write("UPDATE runs SET bytes = ? WHERE run_id = ?", (size, run_id))

    def kept_runs(self) -> list[dict[str, Any]]:
        """Runs whose telemetry is still on disk and no longer recording, oldest first."""
        rows = self._db().execute(
            "SELECT run_id, started_wall, ended_wall, bytes FROM runs WHERE dropped_wall IS NULL"
            " AND status != 'recording' ORDER BY started_wall, run_id"
        )
        return [dict(row) for row in rows]

    def telemetry_bytes(self) -> int:
        row = self._db().execute("SELECT sum(bytes) FROM runs WHERE dropped_wall IS NULL")
        return int(row.fetchone()[0] or 0)

    def run_dropped(self, run_id: str, when_wall: float) -> None:
        self._write(
            "UPDATE runs SET dropped_wall = ?, bytes = 0 WHERE run_id = ?", (when_wall, run_id)
        )

    # --- the audit log -----------------------------------------------------------------------
    def import_audit(self, path: Path) -> int:
        """The audit log's new whole lines (JSON, one entry each) indexed, from where the last
        import ended; the file stays the log, the index is for asking. Returns the entries."""
        db = self._db()
        source = str(path.name)
        row = db.execute("SELECT offset FROM imported WHERE source = ?", (source,)).fetchone()
        offset = int(row[0]) if row else 0
        try:
            with path.open("rb") as f:
                size = f.seek(0, 2)
                if size < offset:  # a new file under the old name
                    offset = 0
                f.seek(offset)
                data = f.read(size - offset)
        except FileNotFoundError:
            return 0
        end = data.rfind(b"\n") + 1
        if end == 0:
            return 0
        rows = []
        for line in data[:end].splitlines():
            try:
                entry = json.loads(line)
                core = tuple(entry.pop(k) for k in AUDIT_FIELDS)
            except (ValueError, KeyError, AttributeError):
                continue  # a line this version cannot read stays in the file
            rows.append((*core, json.dumps(entry) if entry else None))
        with self.batch():
            db.executemany(
                "INSERT INTO audit (time, client, command, result, details) VALUES (?, ?, ?, ?, ?)",
                rows,
            )
            db.execute(
                "INSERT OR REPLACE INTO imported (source, offset) VALUES (?, ?)",
                (source, offset + end),
            )
        return len(rows)

    def audit(self, q: AuditQuery) -> list[dict[str, Any]]:
        where, params = _where(
            ("client = ?", q.client),
            ("command = ?", q.command),
            ("time >= ?", q.since_wall),
            ("time < ?", q.until_wall),
        )
        rows = self._db().execute(
            f"SELECT * FROM audit {where} ORDER BY time, id LIMIT ? OFFSET ?",
            (*params, min(q.limit, MAX_PAGE), q.offset),
        )
        out = []
        for row in rows:
            item = dict(row)
            details = item.pop("details")
            item.update(json.loads(details) if details else {})
            item.pop("id")
            out.append(item)
        return out

    def counts(self) -> dict[str, int]:
        db = self._db()
        return {
            "runs": int(db.execute("SELECT count(*) FROM runs").fetchone()[0]),
            "moves": int(db.execute("SELECT count(*) FROM moves").fetchone()[0]),
        }


def _where(*conditions: tuple[str, Any]) -> tuple[str, tuple[Any, ...]]:
    """A WHERE clause of the conditions whose value is given (None: not asked for)."""
    used = [(sql, value) for sql, value in conditions if value is not None]
    if not used:
        return "", ()
    return "WHERE " + " AND ".join(sql for sql, _ in used), tuple(v for _, v in used)


def _page(table: str, where: str, order: str) -> str:
    """One page of the rows where asks for, in order: the page is found on the (order) index
    alone and only its rows are read, so a deep offset does not read every row before it."""
    return (
        f"SELECT * FROM {table} WHERE rowid IN (SELECT rowid FROM {table} {where}"
        f" ORDER BY {order} LIMIT ? OFFSET ?) ORDER BY {order}"
    )


def _statements(script: str) -> list[str]:
    return [s.strip() for s in script.split(";") if s.strip()]
