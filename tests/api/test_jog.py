"""Continuous jog: it runs while renewed, stops by itself 0.5 s after the last renewal (the
deadman), on POST /jog/stop, and when the hold-to-jog WebSocket closes."""

from __future__ import annotations

import json
import time

import httpx
from websockets.sync.client import connect

from tests.api.conftest import (
    CLIENT_ID,
    Server,
    get_state,
    move_and_settle,
    wait_for_state,
)

VELOCITY_UM_S = 50.0


def _jog_for(client: httpx.Client, velocity_um_s: float, duration_s: float) -> float:
    """Renew the continuous jog every ~0.2 s for duration_s; return the position at the end."""
    end = time.monotonic() + duration_s
    while True:
        response = client.post("/jog/continuous", json={"velocity_um_s": velocity_um_s})
        assert response.status_code == 202, response.text
        if time.monotonic() >= end:
            break
        time.sleep(0.2)
    return float(get_state(client)["position_um"])


def _assert_at_rest(client: httpx.Client) -> float:
    """The position no longer changes: 300 ms of control ticks within a 50 nm band."""
    first = get_state(client)
    positions = [first["position_um"]]
    while True:
        state = get_state(client)
        positions.append(state["position_um"])
        # The mode may flick to precision for a few ms while the reading toggles by one LSB.
        assert state["mode"] in ("holding", "precision"), state
        if state["seq"] - first["seq"] >= 300:
            break
        time.sleep(0.02)
    assert max(positions) - min(positions) <= 0.05, positions
    return float(positions[-1])


def test_continuous_jog_moves_while_renewed_and_the_deadman_stops_it(api: httpx.Client) -> None:
    move_and_settle(api, target_um=100.0)
    start = get_state(api)
    last_renewal = _jog_for(api, VELOCITY_UM_S, 1.0)
    state = get_state(api)
    assert state["mode"] == "jogging"
    # About 50 um in about a second of jogging (timing on a shared machine is loose).
    assert last_renewal - start["position_um"] > 20.0

    # No more renewals: within about a second the jog is over and the table comes to rest.
    wait_for_state(api, lambda s: s["mode"] != "jogging", 1.5, "out of jogging")
    state = wait_for_state(api, lambda s: s["mode"] == "holding", 3.0, "holding")
    rest = _assert_at_rest(api)
    # It stopped about 0.5 s of travel past the last renewal, not much further.
    assert last_renewal <= rest < last_renewal + 0.5 * VELOCITY_UM_S + 15.0
    assert abs(state["target_um"] - rest) <= 0.02


def test_negative_velocity_jogs_the_other_way_and_jog_stop_halts_it(api: httpx.Client) -> None:
    move_and_settle(api, target_um=200.0)
    renewal = _jog_for(api, -VELOCITY_UM_S, 0.6)
    assert renewal < 200.0 - 10.0
    response = api.post("/jog/stop")
    assert response.status_code == 202
    wait_for_state(api, lambda s: s["mode"] == "holding", 2.0, "holding after jog stop")
    rest = _assert_at_rest(api)
    assert renewal - 10.0 < rest <= renewal + 0.05


def test_jog_over_the_websocket_stops_when_the_socket_closes(
    api: httpx.Client, shared_server: Server
) -> None:
    move_and_settle(api, target_um=100.0)
    start = get_state(api)["position_um"]
    audit_before = len(shared_server.audit())
    lease = api.headers["X-Lease-Token"]  # the page sends the lease token it holds
    url = f"{shared_server.ws_url}/api/v1/ws/jog?client={CLIENT_ID}&lease={lease}"
    with connect(url, open_timeout=10) as ws:
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            ws.send(json.dumps({"velocity_um_s": VELOCITY_UM_S}))
            assert json.loads(ws.recv(timeout=5.0)) == {"ok": True}
            time.sleep(0.2)
        state = get_state(api)
        assert state["mode"] == "jogging"
        assert state["position_um"] - start > 20.0
        ws.send(json.dumps({"velocity_um_s": "fast"}))
        assert "error" in json.loads(ws.recv(timeout=5.0))
    # Closing the socket stops the jog (recorded as a jog stop by that client).
    wait_for_state(api, lambda s: s["mode"] != "jogging", 1.5, "out of jogging after close")
    entries = shared_server.audit()[audit_before:]
    assert any(e["command"] == "jog stop" and e["client"] == CLIENT_ID for e in entries), entries
    wait_for_state(api, lambda s: s["mode"] == "holding", 3.0, "holding")
    _assert_at_rest(api)


def test_a_stop_from_anyone_ends_a_held_jog_for_good(
    api: httpx.Client, shared_server: Server
) -> None:
    """Stop always wins: the holder's renewals after another client's Stop are refused and the
    stage stays where it halted, until the button is released and pressed again."""
    move_and_settle(api, target_um=100.0)
    lease = api.headers["X-Lease-Token"]
    url = f"{shared_server.ws_url}/api/v1/ws/jog?client={CLIENT_ID}&lease={lease}"
    with connect(url, open_timeout=10) as ws:
        for _ in range(3):
            ws.send(json.dumps({"velocity_um_s": VELOCITY_UM_S}))
            assert json.loads(ws.recv(timeout=5.0)) == {"ok": True}
            time.sleep(0.2)
        bystander = httpx.post(f"{shared_server.base_url}/api/v1/stop", timeout=10.0)
        assert bystander.status_code == 202  # no lease: a stop is anyone's
        wait_for_state(api, lambda s: s["mode"] == "holding", 3.0, "holding after the stop")
        halted = _assert_at_rest(api)
        for _ in range(4):
            ws.send(json.dumps({"velocity_um_s": VELOCITY_UM_S}))
            reply = json.loads(ws.recv(timeout=5.0))
            assert reply["ended"] is True and "a stop ended this jog" in reply["error"], reply
            time.sleep(0.2)
        state = get_state(api)
        assert state["mode"] == "holding"
        assert abs(state["position_um"] - halted) <= 0.05
    # A new hold (a new socket) jogs again.
    with connect(url, open_timeout=10) as ws:
        ws.send(json.dumps({"velocity_um_s": VELOCITY_UM_S}))
        assert json.loads(ws.recv(timeout=5.0)) == {"ok": True}
        wait_for_state(api, lambda s: s["mode"] == "jogging", 2.0, "jogging on a new hold")
    wait_for_state(api, lambda s: s["mode"] == "holding", 3.0, "holding after release")
