"""Several stages in one console: a console.toml of axes, every axis's routes under
/api/v1/axes/{axis}/, coordinated moves that start every axis at the same tick, E-STOP for all,
the telemetry of every axis on one socket, and one lease for the console."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.sync.client import connect

from backend.benchmarks.harness import REPO
from backend.benchmarks.server import write_console_toml
from tests.api.conftest import (
    TOLERANCE_NM,
    Server,
    get_state,
    move_and_settle,
    wait_for_move,
    wait_for_state,
)

AXES = ["x", "y", "z"]


@pytest.fixture(scope="module")
def xyz(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One console of three simulated axes, shared by the tests that leave it at rest."""
    folder = tmp_path_factory.mktemp("xyz")
    config = folder / "console.toml"
    write_console_toml(config, 3)
    config.write_text(config.read_text() + "soft_min_um = 10.0\n", encoding="utf-8")  # z's own
    server = Server(folder / "data", "--no-viser", "--config", str(config))
    yield server
    server.terminate()


@pytest.fixture
def api(xyz: Server) -> Iterator[httpx.Client]:
    """An operator's client of the three-axis console; it gives the lease back at the end."""
    with xyz.client() as client:
        _at_rest(client)
        yield client
        client.delete("/lease")


def _at_rest(api: httpx.Client, axes: list[str] = AXES) -> None:
    for axis in axes:
        state = api.get(f"/axes/{axis}/state").json()
        if state["mode"] in ("fault", "estop"):
            assert api.post(f"/axes/{axis}/reset").status_code == 202, axis
    for axis in axes:
        deadline = time.monotonic() + 10.0
        while api.get(f"/axes/{axis}/state").json()["mode"] not in ("idle", "holding"):
            assert time.monotonic() < deadline, f"axis {axis} not at rest"
            time.sleep(0.02)


def _serve_exit(tmp_path: Path, toml: str, *files: tuple[str, str]) -> tuple[int, str]:
    config = tmp_path / "console.toml"
    config.write_text(toml, encoding="utf-8")
    for name, text in files:
        (tmp_path / name).write_text(text, encoding="utf-8")
    args = [sys.executable, "-m", "backend.cli", "serve", "--port", "0", "--config", str(config)]
    args += ["--data-dir", str(tmp_path / "data")]
    done = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert done.stdout == "", done.stdout  # it never listened
    return done.returncode, done.stderr.strip()


@pytest.mark.parametrize(
    ("toml", "named"),
    [
        ('[axes.x]\nstage = "sim"\nspeed = 3\n', "axes.x.speed"),
        ('[axes.x]\nstage = "sim"\n[axes.x]\nstage = "sim"\n', "axes.x is given twice"),
        (
            '[axes.x]\nstage = "tcp://127.0.0.1:7700"\n[axes.y]\nstage = "tcp://localhost:7700"\n',
            "axes.y.stage",
        ),
        ('[axes.x]\nplant = "missing.toml"\n', "axes.x.plant missing.toml: no such file"),
        ("[axes.x]\nsoft_min_um = 300.0\nsoft_max_um = 200.0\n", "axes.x.soft_min_um"),
        ('[axes.x]\ncontroller = "fast"\n', "axes.x.controller"),
        ('[axes.X]\nstage = "sim"\n', "axes.X"),
        ("[axes]\n", "no axes"),
        ("[axes.x]\n[store]\nkeep_mb = -1\n", "store.keep_mb"),
        ("[axes.x]\n[store]\nkeep = 5\n", "store.keep"),
        ('[axes.x]\nprofile = "missing.toml"\n', "axes.x.profile"),
    ],
    ids=[
        "unknown key",
        "duplicate",
        "shared port",
        "missing plant",
        "limits",
        "controller",
        "bad name",
        "empty",
        "negative retention",
        "unknown store key",
        "missing profile",
    ],
)
def test_a_bad_console_toml_exits_2_naming_the_key(tmp_path: Path, toml: str, named: str) -> None:
    status, stderr = _serve_exit(tmp_path, toml)
    assert status == 2, stderr
    assert len(stderr.splitlines()) == 1 and named in stderr, stderr
    assert not (tmp_path / "data" / "audit.jsonl").exists()  # nothing started


def test_a_profile_is_read_relative_to_the_console_toml_and_checked(tmp_path: Path) -> None:
    status, stderr = _serve_exit(
        tmp_path,
        '[axes.x]\nprofile = "stage.toml"\n',
        ("stage.toml", "version = 1\n[measured.total_mass_kg]\nvalue = 0.0\n"),
    )
    assert status == 2 and "axes.x.profile" in stderr and "total_mass_kg" in stderr, stderr


def test_a_plant_file_is_read_relative_to_the_console_toml(tmp_path: Path) -> None:
    status, stderr = _serve_exit(
        tmp_path, '[axes.x]\nplant = "heavy.toml"\n', ("heavy.toml", "table_mass_kg = -1.0\n")
    )
    assert status == 2 and "axes.x.plant" in stderr and "table_mass_kg" in stderr, stderr


def test_the_axes_are_listed_in_the_order_given_with_their_own_config(api: httpx.Client) -> None:
    axes = api.get("/axes").json()
    assert [a["name"] for a in axes] == AXES
    assert all(a["stage"] == "sim" and a["state"]["mode"] in ("idle", "holding") for a in axes)
    assert all(a["model"] == "nominal" for a in axes)  # no profile given
    by_name = {a["name"]: a for a in axes}
    assert by_name["z"]["config"]["soft_min_um"] == pytest.approx(10.0)
    assert by_name["x"]["config"]["soft_min_um"] == pytest.approx(-5.0)
    # The one-axis routes of a one-axis console act on the first axis.
    assert api.get("/config").json() == api.get("/axes/x/config").json()
    missing = api.get("/axes/w/state")
    assert missing.status_code == 404 and "no axis 'w'" in missing.json()["detail"]
    assert "x, y, z" in missing.json()["detail"]


def test_each_axis_moves_and_is_configured_on_its_own(api: httpx.Client) -> None:
    record = move_and_settle(api, target_um=120.0)  # POST /move: the first axis
    assert record["axis"] == "x"
    response = api.post("/axes/y/move", json={"target_um": 300.0})
    assert response.status_code == 202, response.text
    y_move = wait_for_move(api, response.json()["move_id"])
    assert y_move["status"] == "settled" and y_move["axis"] == "y", y_move
    assert api.get(f"/axes/y/moves/{y_move['move_id']}").json()["status"] == "settled"
    assert api.get(f"/axes/x/moves/{y_move['move_id']}").status_code == 404
    states = {a: api.get(f"/axes/{a}/state").json() for a in AXES}
    assert abs(states["x"]["position_um"] - 120.0) * 1e3 <= TOLERANCE_NM
    assert abs(states["y"]["position_um"] - 300.0) * 1e3 <= TOLERANCE_NM
    assert states["z"]["target_um"] is None  # z never moved
    # Limits on y alone: x keeps its own.
    patched = api.patch("/axes/y/config", json={"soft_max_um": 400.0})
    assert patched.status_code == 200, patched.text
    try:
        refused = api.post("/axes/y/move", json={"target_um": 450.0})
        assert refused.status_code == 422 and "400" in refused.text, refused.text
        assert api.get("/axes/x/config").json()["soft_max_um"] == pytest.approx(485.0)
    finally:
        assert api.patch("/axes/y/config", json={"soft_max_um": 485.0}).status_code == 200


def test_a_coordinated_move_starts_every_axis_at_the_same_tick(api: httpx.Client) -> None:
    targets = {"x": 80.0, "y": 260.0, "z": 400.0}
    response = api.post("/moves", json={"targets_um": targets})
    assert response.status_code == 202, response.text
    move_id = response.json()["move_id"]
    deadline = time.monotonic() + 15.0
    while True:
        record = api.get(f"/moves/{move_id}").json()
        axes_done = all(
            m["status"] not in ("queued", "moving") and m["metrics"] is not None
            for m in record["axes"].values()
        )
        if axes_done and record["all_settled_s"] is not None:
            break
        assert time.monotonic() < deadline, record
        time.sleep(0.05)
    assert record["status"] == "settled", record
    assert set(record["axes"]) == set(targets)
    for axis, target in targets.items():
        m = record["axes"][axis]
        assert m["axis"] == axis and m["status"] == "settled"
        assert m["target_um"] == pytest.approx(target)
        assert abs(m["metrics"]["final_error_nm"]) <= TOLERANCE_NM
    # The same tick on every axis: their first ticks' deadlines lie within one period.
    assert record["start_spread_ms"] is not None and record["start_spread_ms"] < 1.0, record
    longest = max(m["metrics"]["settle_s"] for m in record["axes"].values())
    assert longest <= record["all_settled_s"] <= longest + 0.002


def test_a_coordinated_move_with_one_bad_target_moves_no_axis(api: httpx.Client) -> None:
    before = {a: api.get(f"/axes/{a}/state").json()["target_um"] for a in AXES}
    for targets, field in (
        ({"x": 100.0, "z": 5.0}, "targets_um.z"),  # z's own soft_min_um is 10
        ({"x": 100.0, "w": 5.0}, "targets_um.w"),
    ):
        response = api.post("/moves", json={"targets_um": targets})
        assert response.status_code == 422, response.text
        assert field in json.dumps(response.json()), response.text
    assert api.post("/moves", json={"targets_um": {}}).status_code == 422
    time.sleep(0.1)
    after = {a: api.get(f"/axes/{a}/state").json()["target_um"] for a in AXES}
    assert after == before


def test_estop_stops_every_axis_and_an_axis_stop_only_its_own(api: httpx.Client) -> None:
    # Long moves from wherever the tests before left each axis (a target where an axis
    # already holds would not move it at all), on the paper's tuning (1.3 s, most of it rough):
    # the default's 0.3 s moves leave a poll starved by a busy machine no time to see them.
    targets = {}
    for axis in AXES:
        at = api.get(f"/axes/{axis}/state").json()["position_um"]
        targets[axis] = 450.0 if at < 235.0 else 20.0
        patched = api.patch(f"/axes/{axis}/config", json={"controller": "paper"})
        assert patched.status_code == 200, patched.text
    try:
        _estop_every_axis_and_stop_one(api, targets)
    finally:
        _at_rest(api)
        for axis in AXES:
            api.patch(f"/axes/{axis}/config", json={"controller": "hybrid"})


def _estop_every_axis_and_stop_one(api: httpx.Client, targets: dict[str, float]) -> None:
    response = api.post("/moves", json={"targets_um": targets})
    assert response.status_code == 202
    for axis in AXES:
        wait_for_state_of(api, axis, lambda s: s["mode"] == "rough", 3.0)
    assert api.post("/axes/y/stop").status_code == 202
    wait_for_state_of(api, "y", lambda s: s["mode"] in ("stopping", "holding", "idle"), 2.0)
    assert api.get("/axes/x/state").json()["mode"] in ("rough", "precision")
    assert api.post("/estop").status_code == 202
    for axis in AXES:
        state = wait_for_state_of(api, axis, lambda s: s["mode"] == "estop", 1.0)
        assert state["vcm_voltage_v"] == 0.0 and state["pzt_voltage_v"] == 0.0
    record = api.get(f"/moves/{response.json()['move_id']}").json()
    assert record["status"] in ("failed", "stopped"), record
    assert api.post("/reset").status_code == 202  # every axis
    for axis in AXES:
        wait_for_state_of(api, axis, lambda s: s["mode"] == "idle", 3.0)


def wait_for_state_of(
    api: httpx.Client, axis: str, predicate: Callable[[dict[str, Any]], bool], timeout_s: float
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        state: dict[str, Any] = api.get(f"/axes/{axis}/state").json()
        if predicate(state):
            return state
        assert time.monotonic() < deadline, f"axis {axis}: last state {state}"
        time.sleep(0.005)


def _read(ws: Any, samples: int, axes: list[str]) -> dict[str, list[int]]:
    """Messages until each of the axes has brought this many samples (at 1 kHz of stage time:
    a busy machine's loops take longer, the stream must still carry every one)."""
    seqs: dict[str, list[int]] = {}
    deadline = time.monotonic() + 15.0
    while min(len(seqs.get(a, ())) for a in axes) < samples:
        assert time.monotonic() < deadline, {a: len(v) for a, v in seqs.items()}
        message = json.loads(ws.recv(timeout=2.0))
        seqs.setdefault(message["axis"], []).extend(s["seq"] for s in message["samples"])
        ws.send(json.dumps({"ack": message["samples"][-1]["seq"], "axis": message["axis"]}))
    return seqs


def test_the_telemetry_socket_carries_every_axis_or_the_ones_asked(xyz: Server) -> None:
    with connect(f"{xyz.ws_url}/api/v1/ws/telemetry?ack=1") as ws:
        seqs = _read(ws, 1000, AXES)
    assert sorted(seqs) == AXES
    for axis, got in seqs.items():
        assert got == list(range(got[0], got[0] + len(got))), f"axis {axis}: a gap"
    with connect(f"{xyz.ws_url}/api/v1/ws/telemetry?ack=1&axes=y") as ws:
        assert sorted(_read(ws, 500, ["y"])) == ["y"]
    with (
        pytest.raises(Exception, match="4404"),
        connect(f"{xyz.ws_url}/api/v1/ws/telemetry?axes=w") as ws,
    ):
        ws.recv(timeout=2.0)


def test_one_lease_covers_every_axis(xyz: Server) -> None:
    with xyz.client("alice") as alice, xyz.client("bob") as bob:
        _at_rest(alice)
        assert alice.post("/lease").status_code == 200
        try:
            for path, body in (
                ("/axes/y/move", {"target_um": 50.0}),
                ("/moves", {"targets_um": {"z": 50.0}}),
                ("/axes/z/jog", {"step_um": 1.0}),
            ):
                refused = bob.post(path, json=body)
                assert refused.status_code == 409 and "alice" in refused.text, (path, refused.text)
            assert bob.post("/axes/z/stop").status_code == 202  # stop needs no lease
        finally:
            alice.delete("/lease")


def test_the_first_axis_routes_are_unchanged_for_a_one_axis_console(server: Server) -> None:
    with server.client() as api:
        assert [a["name"] for a in api.get("/axes").json()] == ["x"]
        record = move_and_settle(api, target_um=60.0)
        assert api.get(f"/axes/x/moves/{record['move_id']}").json()["status"] == "settled"
        state = wait_for_state(api, lambda s: s["mode"] in ("idle", "holding"), 5.0, "at rest")
        assert abs(state["position_um"] - 60.0) * 1e3 <= TOLERANCE_NM
        assert get_state(api)["target_um"] == api.get("/axes/x/state").json()["target_um"]
