"""The index's schema, versioned: MIGRATIONS[i] (SQLite, `PRAGMA user_version`) or
PG_MIGRATIONS[i] (PostgreSQL, the table piezo_schema) takes version i to i + 1."""

from __future__ import annotations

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
    ALTER TABLE runs ADD COLUMN console TEXT NOT NULL DEFAULT '';
    ALTER TABLE moves ADD COLUMN console TEXT NOT NULL DEFAULT '';
    ALTER TABLE moves ADD COLUMN run_id TEXT;
    CREATE INDEX moves_run ON moves (run_id);
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY,
        console TEXT NOT NULL,
        time REAL NOT NULL,
        client TEXT NOT NULL,
        command TEXT NOT NULL,
        result TEXT NOT NULL,
        details TEXT
    );
    CREATE INDEX audit_time ON audit (time);
    CREATE TABLE imported (
        console TEXT NOT NULL,
        source TEXT NOT NULL,
        byte_offset INTEGER NOT NULL,
        PRIMARY KEY (console, source)
    );
    DROP INDEX moves_received;
    CREATE INDEX moves_order ON moves (received_wall, move_id);
    DROP INDEX runs_started;
    CREATE INDEX runs_order ON runs (started_wall, run_id);
    """,
)
AUDIT_FIELDS = ("time", "client", "command", "result")
VERSION = len(MIGRATIONS)
# The same index in PostgreSQL, for many consoles: every row names its console.
PG_MIGRATIONS = (
    """
    CREATE TABLE runs (
        console TEXT NOT NULL,
        run_id TEXT NOT NULL,
        axis TEXT NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('recording', 'complete', 'interrupted')),
        started_wall DOUBLE PRECISION NOT NULL,
        ended_wall DOUBLE PRECISION,
        started_stage_s DOUBLE PRECISION,
        first_seq BIGINT,
        samples BIGINT NOT NULL DEFAULT 0,
        bytes BIGINT NOT NULL DEFAULT 0,
        dropped_wall DOUBLE PRECISION,
        PRIMARY KEY (console, run_id)
    );
    CREATE INDEX runs_order ON runs (console, started_wall, run_id);
    CREATE TABLE moves (
        console TEXT NOT NULL,
        move_id TEXT NOT NULL,
        axis TEXT NOT NULL,
        received_wall DOUBLE PRECISION NOT NULL,
        status TEXT NOT NULL,
        target_um DOUBLE PRECISION NOT NULL,
        start_um DOUBLE PRECISION,
        client TEXT,
        reason TEXT,
        settle_s DOUBLE PRECISION,
        final_error_nm DOUBLE PRECISION,
        metrics TEXT,
        run_id TEXT,
        PRIMARY KEY (console, axis, move_id, received_wall)
    );
    CREATE INDEX moves_run ON moves (console, run_id);
    CREATE INDEX moves_order ON moves (console, received_wall, move_id);
    CREATE INDEX moves_target ON moves (console, target_um);
    CREATE INDEX moves_settle ON moves (console, settle_s);
    CREATE TABLE audit (
        id BIGSERIAL PRIMARY KEY,
        console TEXT NOT NULL,
        time DOUBLE PRECISION NOT NULL,
        client TEXT NOT NULL,
        command TEXT NOT NULL,
        result TEXT NOT NULL,
        details TEXT
    );
    CREATE INDEX audit_time ON audit (console, time);
    CREATE TABLE imported (
        console TEXT NOT NULL,
        source TEXT NOT NULL,
        byte_offset BIGINT NOT NULL,
        PRIMARY KEY (console, source)
    );
    """,
)
PG_VERSION = len(PG_MIGRATIONS)
PG_LOCK = 0x7069657A6F  # the advisory lock consoles take to migrate one at a time
