"""The index of what the console recorded: its runs, every finished move with its metrics, and the
audit log, so that a lab can ask "every move to 400 um last week that took longer than 0.3 s"
without reading the telemetry. By default an SQLite database, one file in the data directory
(`console.sqlite3`); a lab with many consoles can keep it in PostgreSQL instead
(`serve --store postgresql://...`): one schema for all its consoles, each row naming its console
and axis, each console reading its own.

- SQLite in WAL mode: readers (the API) never wait for the recorder's writes, nor it for them.
- The schema is versioned (store/schema.py): MIGRATIONS[i] (SQLite, `PRAGMA user_version`) or
  PG_MIGRATIONS[i] (PostgreSQL, the table piezo_schema) takes version i to i + 1, run in order
  at open, each in one transaction, so an index of an older version is brought up to date and
  one of a newer version is refused, saying so.
- Only the recorder's thread writes, and API requests read, each through its own connection;
  the control loop never touches it.
- At open, runs still marked "recording" (a server killed mid-run) are closed as
  "interrupted", and runs recorded before the index existed (a folder with meta.json) are
  indexed once, with nothing lost.

The 1 kHz telemetry stays in each run's folder in the data directory (backend.runtime.runfiles);
the index keeps its size, and when retention dropped it. The audit log stays a file of JSON
lines, written at each command; the recorder's thread indexes its new lines a few times a
second.
"""

from __future__ import annotations

import contextlib
import json
import socket
import sqlite3
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from backend.runtime.store.queries import MAX_PAGE, AuditQuery, MoveQuery, RunQuery
from backend.runtime.store.schema import (
    AUDIT_FIELDS,
    FILENAME,
    MIGRATIONS,
    PG_LOCK,
    PG_MIGRATIONS,
    PG_VERSION,
    VERSION,
)

__all__ = ["MAX_PAGE", "AuditQuery", "MoveQuery", "RunQuery", "Store", "StoreError", "StoreSpec"]


class StoreError(RuntimeError):
    """The database cannot be used (newer than this version, or not a database)."""


def default_console_name() -> str:
    return socket.gethostname()


@dataclass(frozen=True, slots=True)
class StoreSpec:
    """Where the index lives: url None, SQLite in the data directory; else PostgreSQL."""

    url: str | None = None
    console: str | None = None  # the console's name in a shared store (default: host name)


def redacted(url: str) -> str:
    """A store's URL without its password, to be printed."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return parts._replace(netloc=netloc).geturl()


class Store:
    """The index, in SQLite in data_dir (url None) or in the PostgreSQL database at url
    (`postgresql://user:password@host:port/dbname`), as the console `console`."""

    def __init__(self, data_dir: Path, url: str | None = None, console: str | None = None) -> None:
        self.console = console or default_console_name()
        self.postgres = url is not None
        if url is not None and urlsplit(url).scheme not in ("postgresql", "postgres"):
            raise StoreError(f"--store {redacted(url)}: only postgresql://... is supported")
        self.where = redacted(url) if url is not None else str(data_dir / FILENAME)
        self.path = data_dir / FILENAME
        self._url = url
        self._local = threading.local()
        self._write_lock = threading.RLock()
        self._connections: list[Any] = []
        # Only this console's rows, where several share the index.
        self._mine = ("console = ?", self.console if self.postgres else None)
        try:
            db = self._db()
            if self.postgres:
                self._migrate_postgres(db)
            else:
                db.execute("PRAGMA journal_mode=WAL")
                self._migrate(db)
        except StoreError:
            self.close()
            raise
        except Exception as exc:  # sqlite3.DatabaseError, psycopg.Error
            self.close()
            raise StoreError(f"{self.where}: {exc}".strip()) from None
        self.interrupted_at_open = self._close_interrupted()
        self.imported_at_open = self._import_folders(data_dir / "runs")

    def _db(self) -> Any:
        """This thread's connection (connections are not shared between threads)."""
        db = getattr(self._local, "db", None)
        if db is None:
            if self._url is not None:
                import psycopg
                from psycopg.rows import dict_row

                db = psycopg.connect(
                    self._url, autocommit=True, row_factory=dict_row, connect_timeout=10
                )
            else:
                db = sqlite3.connect(self.path, timeout=10.0, isolation_level=None)
                db.row_factory = sqlite3.Row
                db.execute("PRAGMA synchronous=NORMAL")
                db.execute("PRAGMA busy_timeout=10000")
            self._local.db = db
            self._local.depth = 0
            with self._write_lock:
                self._connections.append(db)
        return db

    def close(self) -> None:
        """Every thread's connection closed (the console is stopping)."""
        with self._write_lock:
            for db in self._connections:
                with contextlib.suppress(Exception):
                    db.close()
            self._connections.clear()
        self._local = threading.local()

    def forget_connection(self) -> None:
        """After an error: this thread connects again at its next use."""
        db = getattr(self._local, "db", None)
        self._local.db = None
        if db is not None:
            with self._write_lock:
                if db in self._connections:
                    self._connections.remove(db)
            with contextlib.suppress(Exception):
                db.close()

    def _sql(self, sql: str) -> str:
        return sql.replace("?", "%s") if self.postgres else sql

    def _exec(self, sql: str, params: tuple[Any, ...] = ()) -> Any:
        return self._db().execute(self._sql(sql), params)

    def _rows(self, sql: str, params: tuple[Any, ...] = ()) -> list[dict[str, Any]]:
        return [dict(row) for row in self._exec(sql, params).fetchall()]

    def _migrate(self, db: sqlite3.Connection) -> None:
        version = int(db.execute("PRAGMA user_version").fetchone()[0])
        self._refuse_newer(version, VERSION)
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

    def _migrate_postgres(self, db: Any) -> None:
        with db.transaction():
            db.execute("SELECT pg_advisory_xact_lock(%s)", (PG_LOCK,))  # one console at a time
            db.execute("CREATE TABLE IF NOT EXISTS piezo_schema (version INTEGER NOT NULL)")
            row = db.execute("SELECT max(version) AS v FROM piezo_schema").fetchone()
            version = int(row["v"] or 0)
            self._refuse_newer(version, PG_VERSION)
            for target in range(version + 1, PG_VERSION + 1):
                for statement in _statements(PG_MIGRATIONS[target - 1]):
                    db.execute(statement)
                db.execute("INSERT INTO piezo_schema (version) VALUES (%s)", (target,))

    def _refuse_newer(self, version: int, known: int) -> None:
        if version > known:
            raise StoreError(
                f"{self.where} has schema version {version}, newer than this console's "
                f"({known}): a newer version of the console wrote it"
            )

    def _write(self, sql: str, params: tuple[Any, ...] = ()) -> Any:
        with self._write_lock:
            return self._exec(sql, params)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """The writes inside, in one transaction: one commit for a recorder pass, not one per
        row. Rolled back, and the error raised, if one fails."""
        with self._write_lock:
            db = self._db()
            if self._local.depth:  # already inside a batch of this thread
                yield
                return
            db.execute("BEGIN" if self.postgres else "BEGIN IMMEDIATE")
            self._local.depth = 1
            try:
                yield
            except BaseException:
                with contextlib.suppress(Exception):
                    db.execute("ROLLBACK")
                raise
            finally:
                self._local.depth = 0
            db.execute("COMMIT")

    # --- runs --------------------------------------------------------------------------------
    def _close_interrupted(self) -> int:
        where, params = _where("status = 'recording'", self._mine)
        cur = self._write(f"UPDATE runs SET status = 'interrupted' {where}", params)
        return int(cur.rowcount)

    def _import_folders(self, runs_dir: Path) -> int:
        """Runs recorded before the index (a folder with meta.json), indexed once."""
        if not runs_dir.is_dir():
            return 0
        where, params = _where(self._mine)
        known = {row["run_id"] for row in self._rows(f"SELECT run_id FROM runs {where}", params)}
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
                "INSERT INTO runs (console, run_id, axis, status, started_wall, ended_wall,"
                " started_stage_s, first_seq, samples) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)"
                " ON CONFLICT DO NOTHING",
                (
                    self.console,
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
            "INSERT INTO runs (console, run_id, axis, status, started_wall, started_stage_s,"
            " first_seq, samples) VALUES (?, ?, ?, 'recording', ?, ?, ?, ?)",
            (
                self.console,
                run["run_id"],
                run["axis"],
                run["started_wall"],
                run["started_stage_s"],
                run["first_seq"],
                run["samples"],
            ),
        )

    def _update_run(self, assignments: str, values: tuple[Any, ...], run_id: str) -> None:
        where, params = _where(("run_id = ?", run_id), self._mine)
        self._write(f"UPDATE runs SET {assignments} {where}", (*values, *params))

    def run_written(self, run_id: str, samples: int) -> None:
        self._update_run("samples = ?", (samples,), run_id)

    def run_ended(self, run_id: str, ended_wall: float, samples: int) -> None:
        self._update_run(
            "status = 'complete', ended_wall = ?, samples = ?", (ended_wall, samples), run_id
        )

    def run_sealed(self, run_id: str, size: int) -> None:
        self._update_run("bytes = ?", (size,), run_id)

    def run_dropped(self, run_id: str, when_wall: float) -> None:
        self._update_run("dropped_wall = ?, bytes = 0", (when_wall,), run_id)

    def runs(self, q: RunQuery) -> list[dict[str, Any]]:
        moves, move_params = _where(
            "m.run_id = runs.run_id",
            ("m.console = ?", self.console if self.postgres else None),
            ("m.status = ?", q.outcome),
            ("m.target_um >= ?", q.target_min_um),
            ("m.target_um <= ?", q.target_max_um),
            ("m.settle_s >= ?", q.settle_min_s),
            ("m.settle_s <= ?", q.settle_max_s),
        )
        asked = len(move_params) > int(self.postgres)  # more than the console's name
        where, params = _where(
            self._mine,
            ("axis = ?", q.axis),
            ("status = ?", q.status),
            ("started_wall >= ?", q.since_wall),
            ("started_wall < ?", q.until_wall),
            (f"EXISTS (SELECT 1 FROM moves m {moves})", move_params if asked else None),
        )
        rows = self._rows(
            self._page("runs", where, _order(q.newest_first, "started_wall", "run_id")),
            (*params, min(q.limit, MAX_PAGE), q.offset),
        )
        for row in rows:
            row.pop("console", None)
        return rows

    def kept_runs(self) -> list[dict[str, Any]]:
        """Runs whose telemetry is still on disk and no longer recording, oldest first."""
        where, params = _where("dropped_wall IS NULL", "status != 'recording'", self._mine)
        return self._rows(
            f"SELECT run_id, started_wall, ended_wall, bytes FROM runs {where}"
            " ORDER BY started_wall, run_id",
            params,
        )

    def telemetry_bytes(self) -> int:
        where, params = _where("dropped_wall IS NULL", self._mine)
        (row,) = self._rows(f"SELECT sum(bytes) AS kept FROM runs {where}", params)
        return int(row["kept"] or 0)

    # --- moves -------------------------------------------------------------------------------
    def move_finished(
        self, move: dict[str, Any], received_wall: float, run_id: str | None = None
    ) -> None:
        """A finished move with its metrics; run_id, the run that recorded it (if one did)."""
        metrics = move.get("metrics") or {}
        key = (
            "console, axis, move_id, received_wall"
            if self.postgres
            else "axis, move_id, received_wall"
        )
        self._write(
            "INSERT INTO moves (console, move_id, axis, received_wall, status, target_um,"
            " start_um, client, reason, settle_s, final_error_nm, metrics, run_id)"
            f" VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT ({key}) DO UPDATE SET"
            " status = excluded.status, reason = excluded.reason, settle_s = excluded.settle_s,"
            " final_error_nm = excluded.final_error_nm, metrics = excluded.metrics",
            (
                self.console,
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
                run_id,
            ),
        )

    def moves(self, q: MoveQuery) -> list[dict[str, Any]]:
        where, params = _where(
            self._mine,
            ("axis = ?", q.axis),
            ("status = ?", q.status),
            ("received_wall >= ?", q.since_wall),
            ("received_wall < ?", q.until_wall),
            ("target_um >= ?", q.target_min_um),
            ("target_um <= ?", q.target_max_um),
            ("settle_s >= ?", q.settle_min_s),
            ("settle_s <= ?", q.settle_max_s),
        )
        rows = self._rows(
            self._page("moves", where, _order(q.newest_first, "received_wall", "move_id")),
            (*params, min(q.limit, MAX_PAGE), q.offset),
        )
        for row in rows:
            row.pop("console", None)
            text = row.pop("metrics")
            row["metrics"] = json.loads(text) if text else None
        return rows

    # --- the audit log -----------------------------------------------------------------------
    def import_audit(self, path: Path) -> int:
        """The audit log's new whole lines (JSON, one entry each) indexed, from where the last
        import ended; the file stays the log, the index is for asking. Returns the entries."""
        source = str(path.name)
        done = self._rows(
            "SELECT byte_offset FROM imported WHERE console = ? AND source = ?",
            (self.console, source),
        )
        offset = int(done[0]["byte_offset"]) if done else 0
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
            rows.append((self.console, *core, json.dumps(entry) if entry else None))
        with self.batch():
            db = self._db()
            if rows:
                db.cursor().executemany(
                    self._sql(
                        "INSERT INTO audit (console, time, client, command, result, details)"
                        " VALUES (?, ?, ?, ?, ?, ?)"
                    ),
                    rows,
                )
            self._exec(
                "INSERT INTO imported (console, source, byte_offset) VALUES (?, ?, ?)"
                " ON CONFLICT (console, source) DO UPDATE SET byte_offset = excluded.byte_offset",
                (self.console, source, offset + end),
            )
        return len(rows)

    def audit(self, q: AuditQuery) -> list[dict[str, Any]]:
        where, params = _where(
            self._mine,
            ("client = ?", q.client),
            ("command = ?", q.command),
            ("time >= ?", q.since_wall),
            ("time < ?", q.until_wall),
        )
        rows = self._rows(
            f"SELECT * FROM audit {where} ORDER BY {_order(q.newest_first, 'time', 'id')}"
            " LIMIT ? OFFSET ?",
            (*params, min(q.limit, MAX_PAGE), q.offset),
        )
        out = []
        for row in rows:
            details = row.pop("details")
            row.update(json.loads(details) if details else {})
            row.pop("id")
            row.pop("console")
            out.append(row)
        return out

    def counts(self) -> dict[str, int]:
        where, params = _where(self._mine)
        return {
            table: int(self._rows(f"SELECT count(*) AS n FROM {table} {where}", params)[0]["n"])
            for table in ("runs", "moves")
        }

    def _page(self, table: str, where: str, order: str) -> str:
        """One page of the rows where asks for, in order. In SQLite the page is found on the
        (order) index alone and only its rows are read, so a deep offset does not read every
        row before it; PostgreSQL plans that itself."""
        if self.postgres:
            return f"SELECT * FROM {table} {where} ORDER BY {order} LIMIT ? OFFSET ?"
        return (
            f"SELECT * FROM {table} WHERE rowid IN (SELECT rowid FROM {table} {where}"
            f" ORDER BY {order} LIMIT ? OFFSET ?) ORDER BY {order}"
        )


def _order(newest_first: bool, *columns: str) -> str:
    """ORDER BY columns, oldest first, or newest first (a page of the latest rows)."""
    return ", ".join(f"{c} DESC" if newest_first else c for c in columns)


def _where(*conditions: str | tuple[str, Any]) -> tuple[str, tuple[Any, ...]]:
    """A WHERE clause of the conditions: a text holds always, (text, value) when the value is
    given (None: not asked for; a tuple: the parameters of a condition with several)."""
    used = [c if isinstance(c, tuple) else (c, ()) for c in conditions]
    used = [(sql, value) for sql, value in used if value is not None]
    if not used:
        return "", ()
    params: list[Any] = []
    for _, value in used:  # a tuple: the parameters of a condition with several (or none)
        params.extend(value if isinstance(value, tuple) else (value,))
    return "WHERE " + " AND ".join(sql for sql, _ in used), tuple(params)


def _statements(script: str) -> list[str]:
    return [s.strip() for s in script.split(";") if s.strip()]
