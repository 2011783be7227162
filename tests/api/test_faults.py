"""Injected stage faults (simulator): the stage drops to safe, says why, and refuses motion."""

from __future__ import annotations

import json

import httpx
import pytest
from websockets.sync.client import connect

from tests.api.conftest import (
    TOLERANCE_NM,
    Server,
    get_state,
    move,
    move_and_settle,
    wait_for_move,
    wait_for_state,
)


def _faulted(state: dict[str, object]) -> bool:
    return state["mode"] == "fault" and state["vcm_voltage_v"] == 0


def test_sensor_dropout_faults_the_stage_with_the_drive_at_zero(server: Server) -> None:
    with (
        server.client() as client,
        connect(f"{server.ws_url}/api/v1/ws/telemetry", open_timeout=10) as ws,
    ):
        move_and_settle(client, target_um=150.0)
        assert get_state(client)["vcm_voltage_v"] != 0  # holding against the preload

        response = client.post("/sim/faults", json={"fault": "sensor_dropout"})
        assert response.status_code == 202
        state = wait_for_state(client, _faulted, 1.0, "faulted with the VCM at zero")
        assert "sensor" in state["fault"]
        assert state["position_um"] is None  # no reading, not a stale number

        # The telemetry stream shows the fault too. A sample's VCM voltage is the amplifier's
        # output at its reading: the first fault sample shows the drive the fault found, every
        # one after it the drive at zero.
        faulted: list[dict[str, object]] = []
        while len(faulted) < 20:
            samples = json.loads(ws.recv(timeout=2.0))["samples"]
            faulted += [s for s in samples if s["mode"] == "fault"]
        assert all(s["position_um"] is None for s in faulted)
        assert [s["vcm_voltage_v"] for s in faulted[1:]] == [0] * (len(faulted) - 1)

        refused = client.post("/move", json={"target_um": 100.0})
        assert refused.status_code == 409
        assert "fault" in refused.json()["detail"] and "sensor" in refused.json()["detail"]

        # While the sensor is still gone, a reset is refused, saying why, and changes nothing.
        refused = client.post("/reset")
        assert refused.status_code == 409, refused.text
        assert "sensor missing" in refused.json()["detail"]
        wait_for_state(client, _faulted, 1.0, "still faulted")
        # Sensor back, reset: moves work again.
        assert client.delete("/sim/faults").status_code == 200
        assert client.post("/reset").status_code == 202
        state = wait_for_state(client, lambda s: s["mode"] == "idle", 2.0, "idle")
        assert state["fault"] is None and state["position_um"] is not None
        record = move_and_settle(client, target_um=100.0)
        assert abs(record["metrics"]["final_error_nm"]) <= TOLERANCE_NM


@pytest.mark.parametrize(
    ("fault", "words"),
    [
        ("sensor_out_of_range", "out of range"),
        ("amplifier_overload", "amplifier"),
        ("pzt_open_circuit", "pzt"),
    ],
)
def test_other_faults_stop_a_move_and_name_themselves(
    api: httpx.Client, fault: str, words: str
) -> None:
    move_and_settle(api, target_um=20.0)
    moving = move(api, target_um=150.0)
    try:
        assert api.post("/sim/faults", json={"fault": fault}).status_code == 202
        state = wait_for_state(api, _faulted, 1.0, "faulted with the VCM at zero")
        assert words in state["fault"].lower()
        # The record follows the loop's events, which may trail the state it publishes by a
        # few ms on a busy host (once in CI: "moving" right after /state showed the fault).
        record = wait_for_move(api, moving, timeout_s=2.0)
        assert record["status"] == "failed" and words in record["reason"].lower(), record
    finally:
        assert api.delete("/sim/faults").status_code == 200
        assert api.post("/reset").status_code == 202
    wait_for_state(api, lambda s: s["mode"] == "idle", 2.0, "idle after clearing")


def test_an_unknown_fault_is_422(api: httpx.Client) -> None:
    response = api.post("/sim/faults", json={"fault": "meteor_strike"})
    assert response.status_code == 422
    assert "fault" in response.text
    assert get_state(api)["fault"] is None
