"""The server process as an operator runs it: crash recovery of recorded runs, a clean stop on
SIGTERM, the API docs, and the refusal to serve a network without a token."""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import pyarrow.parquet as pq
import pytest

from backend.benchmarks.harness import Process, cli
from backend.runtime.store import RunQuery, Store
from tests.api.conftest import Server, get_state, move, wait_for_move

COLUMNS = {"t_s", "target_um", "position_um", "vcm_voltage_v", "pzt_voltage_v", "mode"}


def _jog_until(client: httpx.Client, seconds: float) -> dict[str, object]:
    """Keep a continuous jog going for about `seconds`; return the state seen last."""
    end = None
    while True:
        response = client.post("/jog/continuous", json={"velocity_um_s": 40.0})
        assert response.status_code == 202, response.text
        end = end or time.monotonic() + seconds
        time.sleep(0.1)
        state = get_state(client)
        assert state["mode"] == "jogging", state
        if time.monotonic() >= end:
            return state


def test_a_run_cut_by_sigkill_is_listed_as_interrupted_and_readable(
    start_server: Callable[..., Server], tmp_path: Path
) -> None:
    first = start_server(tmp_path)
    with first.client() as client:
        _jog_until(client, 1.5)
        last_seen = get_state(client)
        first.kill()
    assert last_seen["mode"] == "jogging"

    second = start_server(tmp_path)
    with second.client() as client:
        runs = client.get("/runs").json()
        assert len(runs) == 1, runs
        run = runs[0]
        assert run["status"] == "interrupted"
        response = client.get(f"/runs/{run['run_id']}/telemetry.csv")
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(response.text)))
    assert rows and set(rows[0]) >= COLUMNS
    assert all(None not in row and None not in row.values() for row in rows), "a cut row"
    times = [float(row["t_s"]) for row in rows]
    assert times == sorted(times)
    assert abs(times[-1] - float(last_seen["time_s"])) <= 1.0
    assert "jogging" in {row["mode"] for row in rows}
    positions = [float(row["position_um"]) for row in rows if row["mode"] == "jogging"]
    assert positions[-1] - positions[0] > 20.0  # the jog is in the record


def _terminated_mid_jog(start_server: Callable[..., Server], data_dir: Path) -> tuple[Server, int]:
    server = start_server(data_dir)
    with server.client() as client:
        _jog_until(client, 0.6)
    returncode = server.terminate()
    return server, returncode


def test_sigterm_closes_the_recorder_and_logs_the_stop(
    start_server: Callable[..., Server], tmp_path: Path
) -> None:
    server, returncode = _terminated_mid_jog(start_server, tmp_path)
    assert returncode in (0, -15), server.log()  # not killed for hanging
    audit = server.audit()
    assert (audit[-1]["client"], audit[-1]["command"]) == ("server", "stop")
    assert (audit[0]["client"], audit[0]["command"]) == ("server", "start")
    (run,) = Store(tmp_path).runs(RunQuery())
    assert run["status"] == "complete", run
    assert run["ended_wall"] is not None and run["ended_wall"] >= run["started_wall"]
    folder = tmp_path / "runs" / run["run_id"]
    assert sorted(p.name for p in folder.iterdir()) == ["telemetry.parquet"]  # sealed
    table = pq.read_table(folder / "telemetry.parquet")
    assert table.num_rows == run["samples"] > 500


def test_sigterm_exits_with_status_0(start_server: Callable[..., Server], tmp_path: Path) -> None:
    server, returncode = _terminated_mid_jog(start_server, tmp_path)
    assert returncode == 0, server.log()


def test_docs_page_and_openapi_list_the_api(shared_server: Server) -> None:
    with httpx.Client(base_url=shared_server.base_url, timeout=10.0) as client:
        docs = client.get("/docs")
        assert docs.status_code == 200
        assert docs.headers["content-type"].startswith("text/html")
        assert "swagger" in docs.text.lower() and "openapi.json" in docs.text
        spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    assert "post" in paths["/api/v1/move"]
    for path in ("/api/v1/state", "/api/v1/config", "/api/v1/runs", "/api/v1/jog/continuous"):
        assert path in paths


def test_serving_a_network_address_without_a_token_exits_2_before_binding(
    tmp_path: Path,
) -> None:
    data_dir = tmp_path / "never-created"
    proc = Process(cli("serve", "--host", "0.0.0.0", "--port", "0", "--data-dir", str(data_dir)))
    try:
        status = proc.wait(30)
    except AssertionError:
        pytest.fail("serve --host 0.0.0.0 without a token did not exit: it is serving")
    stdout, stderr = "".join(proc.stdout), "".join(proc.stderr)
    assert status == 2
    assert stdout == ""  # never printed a listening address
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "token" in lines[0] and "0.0.0.0" in lines[0], stderr
    assert not data_dir.exists()  # nothing written


def test_a_run_being_recorded_says_so_and_downloads_while_it_grows(server: Server) -> None:
    with server.client() as api:
        moving = move(api, target_um=450.0)
        deadline = time.monotonic() + 2.0
        while not (runs := api.get("/runs").json()):  # the recorder looks a few times a second
            assert time.monotonic() < deadline, "no run listed 2 s into a move"
            time.sleep(0.02)
        assert runs[-1]["status"] == "recording", runs
        # Downloads while the recorder appends: each one whole rows, as long as it says.
        while api.get(f"/moves/{moving}").json()["status"] in ("queued", "moving"):
            partial = api.get(f"/runs/{runs[-1]['run_id']}/telemetry.csv")
            assert partial.status_code == 200
            assert partial.headers["content-type"].startswith("text/csv")
            lines = partial.text.split("\n")
            assert lines[0].startswith("seq,t_s,") and lines[-1] == ""
            width = lines[0].count(",")
            assert all(line.count(",") == width for line in lines[1:-1])
        assert wait_for_move(api, moving)["status"] == "settled"
        deadline = time.monotonic() + 10.0
        while api.get("/runs").json()[-1]["status"] == "recording":
            assert time.monotonic() < deadline, "the run never ended"
            time.sleep(0.1)
        done = api.get("/runs").json()[-1]
        assert done["status"] == "complete" and done["samples"] > 500
        whole = api.get(f"/runs/{done['run_id']}/telemetry.csv").text
        assert len(whole.splitlines()) == done["samples"] + 1
        # The same samples as Parquet and for numpy, on request.
        rows = list(csv.DictReader(io.StringIO(whole)))
        parquet = api.get(f"/runs/{done['run_id']}/telemetry.parquet")
        assert parquet.status_code == 200
        table = pq.read_table(io.BytesIO(parquet.content))
        assert table.column("seq").to_pylist() == [int(row["seq"]) for row in rows]
        assert table.schema.field("position_um").metadata == {b"unit": b"um"}
        arrays = np.load(io.BytesIO(api.get(f"/runs/{done['run_id']}/telemetry.npz").content))
        positions = np.array([float(row["position_um"]) for row in rows])
        assert np.allclose(arrays["position_um"], positions, atol=1e-5)
        labels = arrays["mode_labels"][arrays["mode"]]
        assert labels.tolist() == [row["mode"] for row in rows]


def test_past_moves_are_kept_across_a_restart_and_found_by_target_and_settle_time(
    start_server: Callable[..., Server], tmp_path: Path
) -> None:
    """GET /moves: every finished move with its metrics, from the index in the data directory,
    so a lab can ask for the moves to one target that took longer than some time."""
    first = start_server(tmp_path)
    with first.client() as client:
        records = [wait_for_move(client, move(client, target_um=t)) for t in (150, 300, 150)]
    assert [r["status"] for r in records] == ["settled"] * 3
    first.terminate()
    second = start_server(tmp_path)
    with second.client() as client:
        listed = client.get("/moves").json()
        assert [m["move_id"] for m in listed] == [r["move_id"] for r in records]
        assert [m["settle_s"] for m in listed] == [r["metrics"]["settle_s"] for r in records]
        to_150 = client.get("/moves", params={"target_min_um": 149, "target_max_um": 151})
        assert [m["target_um"] for m in to_150.json()] == [150.0, 150.0]
        slowest = max(r["metrics"]["settle_s"] for r in records)
        slow = client.get("/moves", params={"settle_min_s": slowest}).json()
        assert [m["metrics"]["settle_s"] for m in slow] == [slowest]
        refused = client.get("/moves", params={"limit": 0})
        assert refused.status_code == 422 and "limit" in refused.text
