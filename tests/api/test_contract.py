"""What no request can get around: Stop and E-STOP get through whatever else a request carries,
limits apply at once, inputs are bounded before they are parsed, and the OpenAPI document says
what the API does."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tests.api.conftest import (
    Server,
    get_state,
    move,
    move_and_settle,
    wait_for_move,
    wait_for_state,
)

TOKEN = "secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DEEP = "[" * 100_000 + "]" * 100_000

# Each kind of malformed request; only the token is checked on Stop and E-STOP.
MALFORMED: dict[str, dict[str, Any]] = {
    "client id of 300 characters": {"headers": {"X-Client-Id": "x" * 300}},
    "client id of 10 KiB": {"headers": {"X-Client-Id": "y" * 10_240}},
    "client id not ASCII": {"headers": {"X-Client-Id": "opérateur"}},
    "forged lease token": {"headers": {"X-Lease-Token": "forged-" * 4}},
    "body of 70 KB": {"content": b"{" + b" " * 70_000 + b"}", "json_type": True},
    "body not JSON": {"content": b"stop now!", "json_type": True},
    "body nested 100,000 deep": {"content": DEEP.encode(), "json_type": True},
    "body of another type": {"content": b"\x00\xff" * 50, "headers": {"Content-Type": "x/y"}},
    "query of 2 KB": {"params": {"why": "z" * 2000}},
}


def _send(client: httpx.Client, path: str, kind: dict[str, Any]) -> httpx.Response:
    headers = dict(AUTH)
    headers.update(kind.get("headers", {}))
    if kind.get("json_type"):
        headers["Content-Type"] = "application/json"
    encoded = {k: v.encode() for k, v in headers.items()}  # a name not ASCII goes as UTF-8
    return client.post(
        path, headers=encoded, content=kind.get("content"), params=kind.get("params")
    )


@pytest.fixture(scope="module")
def secured(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    server = Server(tmp_path_factory.mktemp("contract-console"), "--no-viser", "--token", TOKEN)
    yield server
    server.terminate()


@pytest.fixture
def operator(secured: Server) -> Iterator[httpx.Client]:
    with secured.client(Authorization=f"Bearer {TOKEN}") as client:
        assert client.post("/lease/takeover").status_code == 200
        state = get_state(client)
        if state["mode"] in ("estop", "fault"):
            assert client.post("/reset").status_code == 202
        # The default controller back, at rest: a table holding re-trims (precision) when it
        # drifts out of the tolerance, and a change of controller then is refused (409).
        deadline = time.monotonic() + 10.0
        while True:
            wait_for_state(client, lambda s: s["mode"] in ("idle", "holding"), 10.0, "at rest")
            response = client.patch("/config", json={"controller": "hybrid"})
            if response.status_code != 409 or time.monotonic() > deadline:
                break
        assert response.status_code == 200, response.text
        yield client


def _moving(operator: httpx.Client, target_um: float) -> str:
    """Start a long move and return its id once the table is on its way. On the paper's tuning
    (1.3 s for 450 um, most of it rough): the default's move of 0.3 s was over between two
    polls of a client and a server starved by two CPU hogs. The next test's `operator` puts
    the default back."""
    response = operator.patch("/config", json={"controller": "paper"})
    assert response.status_code == 200, response.text
    move_id = move(operator, target_um=target_um)
    wait_for_state(operator, lambda s: s["mode"] == "rough", 2.0, "rough motion")
    return move_id


@pytest.mark.parametrize("kind", list(MALFORMED), ids=list(MALFORMED))
def test_stop_gets_through_a_malformed_request_and_the_move_stops(
    operator: httpx.Client, secured: Server, kind: str
) -> None:
    move_and_settle(operator, target_um=10.0)
    move_id = _moving(operator, 470.0)
    response = _send(operator, "/stop", MALFORMED[kind])
    assert response.status_code == 202, response.text
    record = wait_for_move(operator, move_id)
    assert record["status"] == "stopped", record
    state = wait_for_state(operator, lambda s: s["mode"] == "holding", 3.0, "holding")
    assert state["position_um"] < 460.0, "the move ran on to its target"
    assert "Traceback" not in "".join(secured.stderr)


@pytest.mark.parametrize("kind", list(MALFORMED), ids=list(MALFORMED))
def test_estop_gets_through_a_malformed_request_and_zeroes_the_drives(
    operator: httpx.Client, secured: Server, kind: str
) -> None:
    move_and_settle(operator, target_um=470.0)
    move_id = _moving(operator, 10.0)
    response = _send(operator, "/estop", MALFORMED[kind])
    assert response.status_code == 202, response.text
    assert wait_for_move(operator, move_id)["status"] != "settled"
    state = wait_for_state(operator, lambda s: s["mode"] == "estop", 1.0, "e-stopped")
    assert state["vcm_voltage_v"] == 0 and state["pzt_voltage_v"] == 0
    assert "Traceback" not in "".join(secured.stderr)


def test_stop_and_estop_still_need_the_token(operator: httpx.Client, secured: Server) -> None:
    with secured.client() as stranger:
        move_id = _moving(operator, 300.0 if get_state(operator)["position_um"] < 200 else 20.0)
        for path in ("/stop", "/estop"):
            assert stranger.post(path).status_code == 401
        assert wait_for_move(operator, move_id)["status"] == "settled"


def test_stop_and_estop_over_the_jog_socket_with_junk_around_them(
    operator: httpx.Client, secured: Server
) -> None:
    """On /ws/jog too: a forged lease and an overlong name change nothing for Stop and
    E-STOP, nor do fields they do not use."""
    query = f"token={TOKEN}&lease=forged&client={'c' * 500}"
    url = f"{secured.ws_url}/api/v1/ws/jog?{query}"
    move_and_settle(operator, target_um=10.0)
    move_id = _moving(operator, 470.0)
    with connect(url, open_timeout=10) as ws:
        ws.send(json.dumps({"command": "stop", "velocity_um_s": "fast", "x": [1] * 100}))
        assert json.loads(ws.recv(timeout=5.0)) == {"ok": True}
    assert wait_for_move(operator, move_id)["status"] == "stopped"
    move_id = _moving(operator, 10.0 if get_state(operator)["position_um"] > 200 else 470.0)
    with connect(url, open_timeout=10) as ws:
        ws.send(json.dumps({"command": "estop", "junk": {"a": None}}))
        assert json.loads(ws.recv(timeout=5.0)) == {"ok": True}
    assert wait_for_move(operator, move_id)["status"] != "settled"
    state = wait_for_state(operator, lambda s: s["mode"] == "estop", 1.0, "e-stopped")
    assert state["vcm_voltage_v"] == 0


# --- limits apply at once ---------------------------------------------------------------------
def test_narrowing_the_limits_under_a_move_is_refused_naming_the_move(
    operator: httpx.Client,
) -> None:
    move_and_settle(operator, target_um=20.0)
    move_id = _moving(operator, 400.0)
    response = operator.patch("/config", json={"soft_max_um": 200.0})
    assert response.status_code == 409, response.text
    detail = response.json()["detail"]
    assert "400" in detail and "200" in detail and "target" in detail, detail
    assert wait_for_move(operator, move_id)["status"] == "settled"
    assert operator.get("/config").json()["soft_max_um"] == pytest.approx(485.0)


def test_limits_that_exclude_where_the_stage_rests_are_refused(operator: httpx.Client) -> None:
    move_and_settle(operator, target_um=100.0)
    response = operator.patch("/config", json={"soft_min_um": 200.0, "soft_max_um": 300.0})
    assert response.status_code == 409, response.text
    detail = response.json()["detail"]
    # The position as the sensor reads it: within 10 nm of 100 um (99.99 at times).
    said = re.fullmatch(
        r"the stage is at (\S+) um, outside the new soft limits 200.0 to 300.0 um.*", detail
    )
    assert said is not None and abs(float(said[1]) - 100.0) <= 0.01 + 1e-9, detail
    config = operator.get("/config").json()
    assert (config["soft_min_um"], config["soft_max_um"]) == pytest.approx((-5.0, 485.0))
    # Limits around the resting stage are fine, and then bind at once.
    response = operator.patch("/config", json={"soft_min_um": 50.0, "soft_max_um": 150.0})
    assert response.status_code == 200, response.text
    refused = operator.post("/move", json={"target_um": 200.0})
    assert refused.status_code == 422 and "50 to 150" in refused.text
    assert operator.patch("/config", json={"soft_min_um": -5.0, "soft_max_um": 485.0}).is_success


# --- bounded inputs ---------------------------------------------------------------------------
def _rss_mb(server: Server) -> float:
    for line in Path(f"/proc/{server.proc.pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_a_100_mb_body_is_413_before_it_is_read(operator: httpx.Client, secured: Server) -> None:
    before = _rss_mb(secured)
    padded = b'{"target_um": 50.0' + b" " * 100_000_000 + b"}"
    response = operator.post("/move", content=padded, headers={"Content-Type": "application/json"})
    assert response.status_code == 413 and "64 KiB" in response.json()["detail"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it comes
        yield b'{"target_um": 50.0'
        for _ in range(100):
            yield b" " * 1_000_000
        yield b"}"

    try:
        response = operator.post(
            "/move", content=chunks(), headers={"Content-Type": "application/json"}
        )
        assert response.status_code == 413
    except httpx.TransportError:
        pass  # the server answered 413 and closed while the rest was still being sent
    assert _rss_mb(secured) - before < 30
    assert get_state(operator)["target_um"] != 50.0


def test_headers_json_depth_and_bodies_over_the_bounds_are_refused_naming_them(
    operator: httpx.Client,
) -> None:
    big_header = operator.post("/move", json={"target_um": 20.0}, headers={"X-Extra": "h" * 9000})
    assert big_header.status_code == 431 and "8192" in big_header.text
    deep = operator.post(
        "/move", content=DEEP[:20_000].encode(), headers={"Content-Type": "application/json"}
    )
    assert deep.status_code == 400 and "32 levels" in deep.json()["detail"]
    nested = {"target_um": 20.0, "x": json.loads("[" * 40 + "]" * 40)}
    assert operator.post("/move", json=nested).status_code == 400
    assert get_state(operator)["target_um"] != 20.0


@pytest.mark.parametrize(
    ("frame", "code", "reason"),
    [
        (b"\x00\x01binary", 1003, "binary"),
        ("j" * 70_000, 1009, ""),
        (DEEP[:60_000], 1007, "deeper than 32"),
        ("{not json", 1007, "not JSON"),
    ],
    ids=["binary", "over 64 KiB", "nested too deep", "not JSON"],
)
@pytest.mark.parametrize("path", ["/ws/jog", "/ws/telemetry"])
def test_a_websocket_frame_out_of_bounds_closes_with_its_code_and_reason(
    secured: Server, path: str, frame: str | bytes, code: int, reason: str
) -> None:
    url = f"{secured.ws_url}/api/v1{path}?token={TOKEN}"
    with connect(url, open_timeout=10, max_size=None) as ws:
        ws.send(frame)
        with pytest.raises(ConnectionClosed) as closed:
            for _ in range(1000):
                ws.recv(timeout=5.0)
    received = closed.value.rcvd
    assert received is not None and received.code == code, closed.value
    assert reason in received.reason
    assert "Traceback" not in "".join(secured.stderr)


# --- the document tells the truth -------------------------------------------------------------
def _operations(spec: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            yield path, method, operation


def test_the_openapi_document_says_what_each_route_returns(secured: Server) -> None:
    spec = httpx.get(f"{secured.base_url}/openapi.json", timeout=10).json()
    schemes = spec["components"]["securitySchemes"]
    assert [s["scheme"] for s in schemes.values()] == ["bearer"]
    for path, method, operation in _operations(spec):
        codes = set(operation["responses"])
        if path != "/api/v1/health":
            assert operation.get("security"), (method, path)
            assert "401" in codes, (method, path)
        for code in codes - {"200", "202", "204"}:
            content = operation["responses"][code].get("content", {})
            assert "application/json" in content, (method, path, code)
    for path in ("/api/v1/move", "/api/v1/jog", "/api/v1/reset", "/api/v1/config"):
        item = spec["paths"][path]
        operation = item.get("post") or item["patch"]
        assert "409" in operation["responses"] and "422" in operation["responses"], path
    csv = spec["paths"]["/api/v1/runs/{run_id}/telemetry.csv"]["get"]["responses"]["200"]
    assert list(csv["content"]) == ["text/csv"]
    models = spec["components"]["schemas"]
    assert len(models["MoveRequest"]["oneOf"]) == 2
    target = models["MoveRequest"]["properties"]["target_um"]
    assert target["type"] == "number"  # not nullable: leave it out instead
    assert (target["minimum"], target["maximum"]) == (-10.0, 490.0)
    by = models["MoveRequest"]["properties"]["by_um"]
    assert (by["minimum"], by["maximum"]) == (-500.0, 500.0)
    velocity = models["JogVelocity"]["properties"]["velocity_um_s"]
    assert (velocity["minimum"], velocity["maximum"]) == (-5000.0, 5000.0)


def test_options_and_405_list_every_method_of_a_route(operator: httpx.Client) -> None:
    options = operator.options("/config")
    assert options.status_code == 204
    assert options.headers["allow"] == "GET, OPTIONS, PATCH"
    wrong = operator.put("/config", json={})
    assert wrong.status_code == 405 and wrong.headers["allow"] == "GET, OPTIONS, PATCH"
    assert "PUT" in wrong.json()["detail"]


def test_without_a_token_the_document_claims_no_security(shared_server: Server) -> None:
    spec = httpx.get(f"{shared_server.base_url}/openapi.json", timeout=10).json()
    assert "securitySchemes" not in spec.get("components", {})
    assert not any(op.get("security") for _, _, op in _operations(spec))
