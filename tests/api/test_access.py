"""Who may command the stage: the bearer token, and the control lease between operators."""

from __future__ import annotations

import json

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


def test_with_a_token_state_changes_need_the_bearer_token(token_server: Server) -> None:
    with (
        token_server.client() as anonymous,
        token_server.client(Authorization="Bearer wrong") as wrong,
        token_server.client(Authorization="Basic secret") as basic,
    ):
        for method, path, body in STATE_CHANGES:
            for client in (anonymous, wrong, basic):
                response = client.request(method, path, json=body)
                assert response.status_code == 401, (method, path, response.text)
                assert response.headers["www-authenticate"].lower().startswith("bearer")
        # Reading needs no token, and none of the refused requests did anything.
        state = get_state(anonymous)
        assert state["mode"] == "idle" and state["target_um"] is None and state["fault"] is None
        assert anonymous.get("/config").json()["soft_max_um"] == pytest.approx(485.0)
        assert anonymous.get("/health").json() == {"status": "ok"}

    with token_server.client(Authorization="Bearer secret") as operator:
        response = operator.post("/move", json={"target_um": 10.0})
        assert response.status_code == 202
        assert wait_for_move(operator, response.json()["move_id"])["status"] == "settled"


def test_with_a_token_the_jog_socket_needs_it_too(token_server: Server) -> None:
    url = f"{token_server.ws_url}/api/v1/ws/jog"
    with pytest.raises(InvalidStatus), connect(url, open_timeout=10):
        pass
    with pytest.raises(InvalidStatus), connect(f"{url}?token=wrong", open_timeout=10):
        pass
    with token_server.client() as watcher:
        assert get_state(watcher)["mode"] == "idle"
        with connect(f"{url}?token=secret", open_timeout=10) as ws:
            ws.send(json.dumps({"velocity_um_s": 20.0}))
            assert json.loads(ws.recv(timeout=5.0)) == {"ok": True}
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
