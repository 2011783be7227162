"""The store as a lab uses it over the API: the audit log asked by command and client;
retention set at run time dropping the oldest runs' telemetry while the index of runs and moves
and the audit log stay, the space used on /health; the index in a real PostgreSQL server."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import httpx
import psycopg

from backend.benchmarks.harness import Process, cli
from tests.api.conftest import CLIENT_ID, Server, move_and_settle


def _runs_finished(api: httpx.Client, count: int) -> list[dict]:
    deadline = time.monotonic() + 15.0
    while True:
        runs = api.get("/runs").json()
        if len(runs) >= count and all(r["status"] == "complete" for r in runs):
            return runs
        assert time.monotonic() < deadline, runs
        time.sleep(0.1)


def test_the_audit_log_is_asked_by_command_and_client(server: Server) -> None:
    with server.client() as api:
        move_and_settle(api, target_um=120.0)
        stopped = httpx.post(
            f"{server.base_url}/api/v1/stop", headers={"X-Client-Id": "bystander"}, timeout=10
        )
        assert stopped.status_code == 202
        deadline = time.monotonic() + 3.0
        while not (stops := api.get("/audit", params={"command": "stop"}).json()):
            assert time.monotonic() < deadline, "the stop never reached the audit index"
            time.sleep(0.1)
        assert [(e["client"], e["result"], e["axis"]) for e in stops] == [
            ("bystander", "accepted", "all")
        ]
        last = api.get("/audit", params={"newest_first": True, "limit": 1}).json()
        assert [(e["client"], e["command"]) for e in last] == [("bystander", "stop")]
        mine = api.get("/audit", params={"client": CLIENT_ID, "command": "move"}).json()
        assert [e["target_um"] for e in mine] == [120.0]
        assert all(e["time"] <= time.time() for e in mine)
        refused = api.get("/audit", params={"limit": 0})
        assert refused.status_code == 422 and "limit" in refused.text


def test_retention_set_at_run_time_drops_the_oldest_telemetry_and_keeps_the_index(
    server: Server,
) -> None:
    with server.client() as api:
        for target in (100.0, 300.0, 150.0):
            move_and_settle(api, target_um=target)
            time.sleep(1.2)  # the run ends one second after the stage is back at rest
        runs = _runs_finished(api, 3)
        used = api.get("/health").json()["telemetry_mb"]
        assert sum(r["bytes"] for r in runs) > 0
        assert abs(used - sum(r["bytes"] for r in runs) / 1e6) <= 0.0005  # MB to the kB
        bad = api.patch("/config", json={"retention_max_mb": -1})
        assert bad.status_code == 422 and "retention_max_mb" in bad.text
        assert api.get("/config").json()["retention_max_mb"] is None  # changed nothing
        # Keep about the newest run's worth: the two older ones go, oldest first.
        keep_mb = (runs[-1]["bytes"] + runs[-2]["bytes"] // 2) / 1e6
        config = api.patch("/config", json={"retention_max_mb": keep_mb})
        assert config.status_code == 200, config.text
        assert config.json()["retention_max_mb"] == keep_mb
        deadline = time.monotonic() + 3.0
        while not api.get("/runs").json()[1].get("dropped_wall"):
            assert time.monotonic() < deadline, "retention never ran"
            time.sleep(0.1)
        after = api.get("/runs").json()
        assert [r["dropped_wall"] is not None for r in after] == [True, True, False]
        assert [r["bytes"] for r in after] == [0, 0, runs[-1]["bytes"]]
        gone = api.get(f"/runs/{after[0]['run_id']}/telemetry.csv")
        assert gone.status_code == 404 and "retention" in gone.json()["detail"]
        kept = api.get(f"/runs/{after[-1]['run_id']}/telemetry.csv")
        assert kept.status_code == 200 and kept.text.startswith("seq,t_s,")
        assert [m["target_um"] for m in api.get("/moves").json()] == [100.0, 300.0, 150.0]
        last_two = api.get("/moves", params={"newest_first": True, "limit": 2}).json()
        assert [m["target_um"] for m in last_two] == [150.0, 300.0]  # the page's moves table
        newest = api.get("/runs", params={"newest_first": True, "limit": 1}).json()
        assert [r["run_id"] for r in newest] == [after[-1]["run_id"]]
        assert api.get("/health").json()["telemetry_mb"] < used
        entries = api.get("/audit", params={"command": "config"}).json()
        assert entries[-1]["changes"] == {"retention_max_mb": keep_mb}
        # 0: no limit again.
        assert api.patch("/config", json={"retention_max_mb": 0}).json()["retention_max_mb"] is None


def test_a_console_keeps_its_index_in_postgresql_and_finds_it_after_a_restart(
    start_server: Callable[..., Server], tmp_path: Path, postgres_db: str
) -> None:
    """serve --store postgresql://...: moves and the audit log in a real PostgreSQL server,
    each row naming the console; a restart on another data directory finds them there."""
    first = start_server(tmp_path / "a", "--store", postgres_db, "--console-name", "lab-a")
    assert f"index: {postgres_db}" in first.log()
    with first.client() as api:
        move_and_settle(api, target_um=222.0)
        assert api.get("/axes/x/diagnostics").json()["store"] == postgres_db
    first.terminate()
    again = start_server(tmp_path / "b", "--store", postgres_db, "--console-name", "lab-a")
    with again.client() as api:
        assert [m["target_um"] for m in api.get("/moves").json()] == [222.0]
        move_and_settle(api, target_um=233.0)
        newest = api.get("/moves", params={"newest_first": True, "limit": 1}).json()
        assert [m["target_um"] for m in newest] == [233.0]  # ORDER BY ... DESC in PostgreSQL too
        assert any(e["command"] == "move" for e in api.get("/audit").json())
    with psycopg.connect(postgres_db) as db:
        rows = db.execute("SELECT console, axis, target_um FROM moves").fetchall()
    assert sorted(rows) == [("lab-a", "x", 222.0), ("lab-a", "x", 233.0)]


def test_a_store_that_cannot_be_reached_stops_the_start_naming_it_without_its_password(
    tmp_path: Path,
) -> None:
    url = "postgresql://piezo:hunter2@127.0.0.1:1/lab"
    proc = Process(cli("serve", "--port", "0", "--data-dir", str(tmp_path), "--store", url))
    status = proc.wait(60)
    stderr = "".join(proc.stderr)
    assert status == 2, stderr
    assert "the store cannot be used" in stderr and "127.0.0.1:1" in stderr, stderr
    assert "hunter2" not in stderr


def test_retention_and_the_store_come_from_console_toml(
    start_server: Callable[..., Server], tmp_path: Path, postgres_db: str
) -> None:
    config = tmp_path / "console.toml"
    config.write_text(
        f'[axes.x]\nstage = "sim"\n[store]\nkeep_mb = 0.5\nkeep_days = 30\n'
        f'url = "{postgres_db}"\nconsole_name = "from-toml"\n',
        encoding="utf-8",
    )
    server = start_server(tmp_path / "data", "--config", str(config))
    with server.client() as api:
        config_view = api.get("/config").json()
        assert (config_view["retention_max_mb"], config_view["retention_max_days"]) == (0.5, 30)
        move_and_settle(api, target_um=50.0)
        deadline = time.monotonic() + 3.0
        with psycopg.connect(postgres_db, autocommit=True) as db:
            while not (rows := db.execute("SELECT console FROM moves").fetchall()):
                assert time.monotonic() < deadline, "the move never reached the index"
                time.sleep(0.1)
        assert rows == [("from-toml",)]


def test_each_move_names_its_run_and_runs_are_found_by_their_moves(server: Server) -> None:
    with server.client() as api:
        for target in (100.0, 300.0):
            move_and_settle(api, target_um=target)
            time.sleep(1.2)  # its run ends a second after the stage is back at rest
        _runs_finished(api, 2)
        moves = api.get("/moves").json()
        assert [m["target_um"] for m in moves] == [100.0, 300.0]
        assert all(m["run_id"] for m in moves) and moves[0]["run_id"] != moves[1]["run_id"]
        found = api.get("/runs", params={"target_min_um": 299, "target_max_um": 301}).json()
        assert [r["run_id"] for r in found] == [moves[1]["run_id"]]
        telemetry = api.get(f"/runs/{found[0]['run_id']}/telemetry.csv").text
        assert ",300.00000," in telemetry  # that run recorded the move to 300 um
        assert api.get("/runs", params={"outcome": "failed"}).json() == []
        bad = api.get("/runs", params={"outcome": "lost"})
        assert bad.status_code == 422 and "outcome" in bad.text
