"""Who may command the stage: the bearer token, and the control lease between operators."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from tests.api.conftest import Server, get_state, move, wait_for_move, wait_for_state

STATE_CHANGES = [
    ("POST", "/move", {"target_um": 10.0}),
    ("POST", "/jog", {"step_um": 1.0}),
    ("POST", "/jog/continuous", {"velocity_um_s": 20.0}),
    ("POST", "/jog/stop", None),
    ("POST", "/stop", None),
    ("POST", "/estop", None),
    ("POST", "/reset", None),
    ("PATCH", "/config", {"soft_max_um": 300.0}),
    ("POST", "/lease/takeover", None),
    ("POST", "/sim/faults", {"fault": "sensor_dropout"}),
]


READS = ["/state", "/config", "/lease", "/runs", "/moves/none", "/telemetry/clients", "/scene"]


def _refused_without_the_token(server: Server, requests: list[tuple[str, str, Any]]) -> None:
    with (
        server.client() as anonymous,
        server.client(Authorization="Bearer wrong") as wrong,
        server.client(Authorization="Basic secret") as basic,
    ):
        for method, path, body in requests:
            for client in (anonymous, wrong, basic):
                response = client.request(method, path, json=body)
                assert response.status_code == 401, (method, path, response.text)
                assert response.headers["www-authenticate"].lower().startswith("bearer")
                assert response.json()["detail"] == "missing or wrong bearer token"


def test_with_a_token_state_changes_and_reads_need_the_bearer_token(token_server: Server) -> None:
    _refused_without_the_token(token_server, [*STATE_CHANGES, *(("GET", p, None) for p in READS)])
    with token_server.client() as anonymous:
        assert anonymous.get("/health").json() == {"status": "ok"}  # for orchestrators
    with token_server.client(Authorization="Bearer secret") as operator:
        # None of the refused requests did anything.
        state = get_state(operator)
        assert state["mode"] == "idle" and state["target_um"] is None and state["fault"] is None
        assert operator.get("/config").json()["soft_max_um"] == pytest.approx(485.0)
        assert operator.get("/runs").json() == []
        response = operator.post("/move", json={"target_um": 10.0})
        assert response.status_code == 202
        assert wait_for_move(operator, response.json()["move_id"])["status"] == "settled"
        runs = operator.get("/runs").json()
        assert runs
        path = f"/runs/{runs[0]['run_id']}/telemetry.csv"
        assert operator.get(path).status_code == 200
    with token_server.client() as anonymous:
        assert anonymous.get(path).status_code == 401


def test_public_read_opens_reads_but_not_commands(
    start_server: Callable[..., Server], tmp_path: Path
) -> None:
    server = start_server(tmp_path, "--token", "secret", "--public-read")
    _refused_without_the_token(server, STATE_CHANGES)
    with server.client() as anonymous:
        state = get_state(anonymous)
        assert state["mode"] == "idle" and state["target_um"] is None
        for path in READS[:-3]:
            assert anonymous.get(path).status_code in (200, 404), path
        with connect(f"{server.ws_url}/api/v1/ws/telemetry", open_timeout=10) as ws:
            assert json.loads(ws.recv(timeout=5.0))["samples"]


def test_with_a_token_the_telemetry_socket_needs_it(token_server: Server) -> None:
    url = f"{token_server.ws_url}/api/v1/ws/telemetry"
    for bad in (url, f"{url}?token=wrong"):
        with pytest.raises(InvalidStatus), connect(bad, open_timeout=10):
            pass
    with connect(f"{url}?token=secret", open_timeout=10) as ws:  # as the page does
        assert json.loads(ws.recv(timeout=5.0))["samples"]
    header = {"Authorization": "Bearer secret"}  # as the Python client does
    with connect(url, open_timeout=10, additional_headers=header) as ws:
        assert json.loads(ws.recv(timeout=5.0))["samples"]


def test_with_a_token_the_jog_socket_needs_it_too(token_server: Server) -> None:
    url = f"{token_server.ws_url}/api/v1/ws/jog"
    with pytest.raises(InvalidStatus), connect(url, open_timeout=10):
        pass
    with pytest.raises(InvalidStatus), connect(f"{url}?token=wrong", open_timeout=10):
        pass
    with token_server.client(Authorization="Bearer secret") as watcher:
        assert get_state(watcher)["mode"] == "idle"
        with connect(f"{url}?token=secret", open_timeout=10) as ws:
            ws.send(json.dumps({"velocity_um_s": 20.0}))
            reply = json.loads(ws.recv(timeout=5.0))
            assert reply["ok"] is True and isinstance(reply["lease_token"], str)
            wait_for_state(watcher, lambda s: s["mode"] == "jogging", 2.0, "jogging")
        wait_for_state(watcher, lambda s: s["mode"] != "jogging", 1.5, "jog over")


def test_another_clients_command_is_409_naming_the_holder_until_takeover(server: Server) -> None:
    with server.client("alice") as alice, server.client("bob") as bob:
        assert wait_for_move(alice, move(alice, target_um=50.0))["status"] == "settled"
        assert alice.get("/lease").json()["holder"] == "alice"

        for method, path, body in (
            ("POST", "/move", {"target_um": 80.0}),
            ("POST", "/jog", {"step_um": 1.0}),
            ("POST", "/jog/continuous", {"velocity_um_s": 20.0}),
            ("PATCH", "/config", {"soft_max_um": 300.0}),
            ("POST", "/reset", None),
        ):
            response = bob.request(method, path, json=body)
            assert response.status_code == 409, (path, response.text)
            assert "alice" in response.json()["detail"]
        assert bob.post("/lease").status_code == 409
        state = get_state(bob)
        assert state["mode"] == "holding" and abs(state["target_um"] - 50.0) < 1e-9

        response = bob.post("/lease/takeover")
        assert response.status_code == 200
        assert response.json()["holder"] == "bob"
        assert wait_for_move(bob, move(bob, target_um=80.0))["status"] == "settled"
        refused = alice.post("/move", json={"target_um": 10.0})
        assert refused.status_code == 409 and "bob" in refused.json()["detail"]

        # Safety commands are anyone's: alice (not the holder) may stop and e-stop.
        assert bob.post("/jog/continuous", json={"velocity_um_s": 50.0}).status_code == 202
        wait_for_state(alice, lambda s: s["mode"] == "jogging", 2.0, "jogging")
        assert alice.post("/stop").status_code == 202
        wait_for_state(alice, lambda s: s["mode"] == "holding", 2.0, "holding after stop")
        assert alice.post("/estop").status_code == 202
        wait_for_state(
            alice, lambda s: s["mode"] == "estop" and s["vcm_voltage_v"] == 0, 1.0, "e-stopped"
        )

    audit = server.audit()
    acquired = [e for e in audit if e["command"] == "lease acquire" and e["result"] == "ok"]
    assert acquired and acquired[0]["client"] == "alice"
    takeovers = [e for e in audit if e["command"] == "lease takeover"]
    assert len(takeovers) == 1
    assert takeovers[0]["client"] == "bob" and takeovers[0]["previous"] == "alice"
    assert audit.index(acquired[0]) < audit.index(takeovers[0])
    assert any(e["command"] == "stop" and e["client"] == "alice" for e in audit)
    assert any(e["command"] == "estop" and e["client"] == "alice" for e in audit)


def test_the_lease_is_proved_by_its_token_not_by_a_name(server: Server) -> None:
    """A client id is a display name: sending the holder's name does not make one the holder,
    nor does a made-up token; the token the server issued does, over REST and /ws/jog."""
    with (
        server.client("alice") as alice,
        server.client("alice", keep_lease=False) as mallory,
        server.client("mallory", keep_lease=False) as guesser,
    ):
        response = alice.post("/move", json={"target_um": 30.0})
        assert response.status_code == 202
        token = response.headers["x-lease-token"]
        assert len(token) >= 20
        wait_for_move(alice, response.json()["move_id"])
        assert alice.get("/lease").json() | {"since_s": 0, "since_wall": 0} == {
            "holder": "alice",
            "since_s": 0,
            "since_wall": 0,
            "yours": True,
        }
        assert mallory.get("/lease").json()["yours"] is False

        forged = [
            mallory.post("/move", json={"target_um": 60.0}),
            guesser.post("/move", json={"target_um": 60.0}, headers={"X-Lease-Token": "x" * 24}),
            guesser.post("/move", json={"target_um": 60.0}, headers={"X-Lease-Token": token[:-1]}),
            mallory.patch("/config", json={"soft_max_um": 300.0}),
            mallory.delete("/lease"),
            mallory.post("/lease"),
        ]
        for response in forged:
            assert response.status_code == 409, response.text
            assert "'alice'" in response.json()["detail"]
        url = f"{server.ws_url}/api/v1/ws/jog?client=alice&lease=forged"
        with connect(url, open_timeout=10) as ws:
            ws.send(json.dumps({"velocity_um_s": 50.0}))
            assert "'alice'" in json.loads(ws.recv(timeout=5.0))["error"]
        state = get_state(alice)
        assert state["mode"] == "holding" and abs(state["target_um"] - 30.0) < 1e-9
        assert alice.get("/config").json()["soft_max_um"] == pytest.approx(485.0)
        refusals = [e for e in server.audit() if e["result"].startswith("refused")]
        assert [e["command"] for e in refusals] == [
            "move",
            "move",
            "move",
            "config",
            "lease release",
            "lease acquire",
            "jog",
        ], refusals

        # The real token works from any connection, named anything.
        with connect(f"{server.ws_url}/api/v1/ws/jog?lease={token}", open_timeout=10) as ws:
            ws.send(json.dumps({"velocity_um_s": 50.0}))
            assert json.loads(ws.recv(timeout=5.0)) == {"ok": True}
            wait_for_state(alice, lambda s: s["mode"] == "jogging", 2.0, "jogging")
        wait_for_state(alice, lambda s: s["mode"] == "holding", 3.0, "holding after the jog")
        assert alice.delete("/lease").json()["holder"] is None


def test_a_refused_first_command_still_hands_over_the_lease_it_took(server: Server) -> None:
    """Nobody holds control; the first command takes it and is then refused by the stage (a
    reset while the fault persists). Its 409 carries the lease token, so the caller can go on:
    the lease is never left with a client that does not know its token."""
    with server.client("first") as first:
        assert first.post("/sim/faults", json={"fault": "amplifier_overload"}).status_code == 202
        wait_for_state(first, lambda s: s["mode"] == "fault", 5.0, "fault")
        assert first.get("/lease").json()["holder"] is None
        refused = first.post("/reset")
        assert refused.status_code == 409 and "amplifier overload" in refused.json()["detail"]
        assert refused.headers.get("x-lease-token")
        assert first.get("/lease").json() | {"since_s": 0, "since_wall": 0} == {
            "holder": "first",
            "since_s": 0,
            "since_wall": 0,
            "yours": True,
        }
        assert first.delete("/sim/faults").status_code == 200
        assert first.post("/reset").status_code == 202
        wait_for_state(first, lambda s: s["mode"] == "idle", 5.0, "idle")
