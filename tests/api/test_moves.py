"""Moves as an operator sends them over HTTP: absolute, relative, tweak jogs, stop, e-stop."""

from __future__ import annotations

import json
import time
from typing import Any

import httpx
from websockets.sync.client import connect

from tests.api.conftest import (
    TOLERANCE_NM,
    TOLERANCE_UM,
    Server,
    get_state,
    move,
    move_and_settle,
    wait_for_move,
    wait_for_state,
)


def test_move_returns_202_with_an_id_and_settles_within_10_nm(api: httpx.Client) -> None:
    response = api.post("/move", json={"target_um": 123.45})
    assert response.status_code == 202
    body = response.json()
    assert set(body) == {"move_id"} and isinstance(body["move_id"], str) and body["move_id"]

    record = wait_for_move(api, body["move_id"])
    assert record["status"] == "settled", record
    assert abs(record["target_um"] - 123.45) < 1e-9
    metrics = record["metrics"]
    assert metrics["settle_s"] is not None and 0 < metrics["settle_s"] < 5
    assert abs(metrics["final_error_nm"]) <= TOLERANCE_NM
    state = get_state(api)
    assert state["mode"] == "holding"
    assert abs(state["position_um"] - 123.45) <= TOLERANCE_UM


def test_an_unknown_move_id_is_404(api: httpx.Client) -> None:
    assert api.get("/moves/no-such-move").status_code == 404


def test_relative_move_ends_at_the_previous_target_plus_by_um(api: httpx.Client) -> None:
    move_and_settle(api, target_um=100.0)
    record = move_and_settle(api, by_um=2.5)
    assert abs(record["target_um"] - 102.5) < 1e-9
    assert abs(record["metrics"]["final_error_nm"]) <= TOLERANCE_NM
    record = move_and_settle(api, by_um=-40.0)
    assert abs(record["target_um"] - 62.5) < 1e-9
    assert abs(get_state(api)["position_um"] - 62.5) <= TOLERANCE_UM


def test_relative_move_during_a_move_counts_from_that_moves_target(api: httpx.Client) -> None:
    move_and_settle(api, target_um=50.0)
    first = move(api, target_um=300.0)
    # Wait until the stage has taken the first move (so its target is "the previous target").
    wait_for_state(api, lambda s: s["target_um"] is not None and s["target_um"] > 299, 2.0, "")
    second = move(api, by_um=10.0)
    assert wait_for_move(api, first)["status"] == "superseded"
    record = wait_for_move(api, second)
    assert record["status"] == "settled", record
    assert abs(record["target_um"] - 310.0) < 1e-9
    assert abs(get_state(api)["position_um"] - 310.0) <= TOLERANCE_UM


def test_tweak_jog_moves_by_one_um(api: httpx.Client) -> None:
    move_and_settle(api, target_um=60.0)
    before = get_state(api)
    response = api.post("/jog", json={"step_um": 1})
    assert response.status_code == 202
    record = wait_for_move(api, response.json()["move_id"])
    assert record["status"] == "settled", record
    after = get_state(api)
    assert abs(after["target_um"] - (before["target_um"] + 1.0)) < 1e-9
    # Both readings are within 10 nm of their targets.
    assert abs(after["position_um"] - before["position_um"] - 1.0) <= 2 * TOLERANCE_UM

    record = wait_for_move(api, api.post("/jog", json={"step_um": -1}).json()["move_id"])
    assert record["status"] == "settled"
    assert abs(get_state(api)["position_um"] - 60.0) <= TOLERANCE_UM


def _samples_until(ws: Any, done: Any, timeout_s: float) -> list[dict[str, Any]]:
    """Telemetry samples until done(sample) holds for one of them (or fail after timeout_s)."""
    samples: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for sample in json.loads(ws.recv(timeout=2.0))["samples"]:
            samples.append(sample)
            if done(sample):
                return samples  # up to and with this one, not the rest of its batch
    modes = sorted({s["mode"] for s in samples})
    raise AssertionError(f"condition not seen in telemetry within {timeout_s} s; modes {modes}")


def test_stop_goes_through_stopping_to_holding_and_the_table_rests(
    api: httpx.Client, shared_server: Server
) -> None:
    move_and_settle(api, target_um=100.0)
    with connect(f"{shared_server.ws_url}/api/v1/ws/telemetry", open_timeout=10) as ws:
        assert api.post("/jog/continuous", json={"velocity_um_s": 100}).status_code == 202
        wait_for_state(api, lambda s: s["mode"] == "jogging", 2.0, "jogging")
        wait_for_state(api, lambda s: s["position_um"] > 102, 2.0, "moving")
        response = api.post("/stop")
        assert response.status_code == 202
        at_stop = get_state(api)["position_um"]
        seen_stopping = False

        def held_after_stopping(sample: dict[str, Any]) -> bool:
            nonlocal seen_stopping
            seen_stopping = seen_stopping or sample["mode"] == "stopping"
            return seen_stopping and sample["mode"] == "holding"

        samples = _samples_until(ws, held_after_stopping, 3.0)
        # 300 ms of samples once holding: the table is at rest.
        rest: list[dict[str, Any]] = []
        while len(rest) < 300:
            rest.extend(json.loads(ws.recv(timeout=2.0))["samples"])
    modes = [s["mode"] for s in samples]
    modes = modes[modes.index("jogging") :]  # before it: holding at 100 um, with touch-ups
    first_stopping = modes.index("stopping")
    assert "holding" in modes[first_stopping:]
    assert all(m in ("jogging", "stopping", "holding") for m in modes), sorted(set(modes))
    assert {s["mode"] for s in rest} <= {"holding", "precision"}  # precision: a 1-LSB touch-up
    positions = [s["position_um"] for s in rest[100:]]
    assert max(positions) - min(positions) <= 0.05
    # It halts where it was (at 100 um/s the stopping distance is small), not at a far target.
    assert abs(positions[-1] - at_stop) < 5.0


def test_estop_zeroes_the_drives_latches_and_reset_brings_back_control(
    api: httpx.Client,
) -> None:
    move_and_settle(api, target_um=20.0)
    moving = move(api, target_um=200.0)
    assert api.post("/estop").status_code == 202
    state = wait_for_state(
        api,
        lambda s: s["mode"] == "estop" and s["vcm_voltage_v"] == 0 and s["pzt_voltage_v"] == 0,
        1.0,
        "e-stopped with both drives at zero",
    )
    assert state["fault"]
    record = wait_for_move(api, moving)
    assert record["status"] == "failed" and "e-stop" in record["reason"]

    for path, body in (
        ("/move", {"target_um": 50.0}),
        ("/move", {"by_um": 1.0}),
        ("/jog", {"step_um": 1.0}),
        ("/jog/continuous", {"velocity_um_s": 20.0}),
    ):
        response = api.post(path, json=body)
        assert response.status_code == 409, (path, response.text)
        assert "estop" in response.json()["detail"]
    state = get_state(api)
    assert state["mode"] == "estop"
    assert state["vcm_voltage_v"] == 0 and state["pzt_voltage_v"] == 0

    assert api.post("/reset").status_code == 202
    wait_for_state(api, lambda s: s["mode"] == "idle", 2.0, "idle after reset")
    record = move_and_settle(api, target_um=80.0)
    assert abs(record["metrics"]["final_error_nm"]) <= TOLERANCE_NM
    assert abs(get_state(api)["position_um"] - 80.0) <= TOLERANCE_UM
