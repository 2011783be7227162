"""The telemetry WebSocket: every 1 kHz sample, in order, in batches many times a second."""

from __future__ import annotations

import base64
import itertools
import json
import os
import socket
import time
from typing import Any

import httpx
from websockets.sync.client import connect

from tests.api.conftest import MODES, TOLERANCE_UM, Server, move, wait_for_move

FIELDS = {"seq", "t_s", "position_um", "target_um", "vcm_voltage_v", "pzt_voltage_v", "mode"}


def test_telemetry_streams_every_sample_in_order_at_1_khz(
    api: httpx.Client, shared_server: Server
) -> None:
    messages: list[list[dict[str, Any]]] = []
    with connect(f"{shared_server.ws_url}/api/v1/ws/telemetry", open_timeout=10) as ws:
        messages.append(json.loads(ws.recv(timeout=5.0))["samples"])
        started = time.monotonic()
        moving = move(api, target_um=222.0)
        while time.monotonic() - started < 2.0:
            message = json.loads(ws.recv(timeout=5.0))
            assert set(message) == {"samples"}
            messages.append(message["samples"])
        elapsed = time.monotonic() - started
    assert wait_for_move(api, moving)["status"] == "settled"

    samples = [s for batch in messages for s in batch]
    assert all(batch for batch in messages)
    assert all(set(s) >= FIELDS for s in samples)
    assert all(s["mode"] in MODES for s in samples)
    seqs = [s["seq"] for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "gaps or repeats in seq"
    # One sample per millisecond of stage time.
    steps = [b["t_s"] - a["t_s"] for a, b in itertools.pairwise(samples)]
    assert all(abs(step - 1e-3) < 1e-5 for step in steps)

    assert (len(messages) - 1) / elapsed >= 30, f"{len(messages)} messages in {elapsed:.2f} s"
    rate = (len(samples) - len(messages[0])) / elapsed
    assert 800 <= rate <= 1250, f"{rate:.0f} samples per second"

    # The stream shows the move: the new target, then the table arriving there.
    after = [s for s in samples if s["target_um"] is not None and abs(s["target_um"] - 222) < 1e-6]
    assert after and {"rough", "holding"} <= {s["mode"] for s in after}
    assert abs(after[-1]["position_um"] - 222.0) <= TOLERANCE_UM


def test_a_slow_client_loses_its_oldest_messages_and_never_stalls_the_others(
    api: httpx.Client, shared_server: Server
) -> None:
    """A client that stops reading gets a bounded queue: the oldest messages are dropped and
    counted, while a client that keeps up still receives every sample, without a gap."""
    # A stuck client: it upgrades to a WebSocket, then never reads another byte.
    slow = socket.create_connection(("127.0.0.1", shared_server.port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    upgrade = (
        "GET /api/v1/ws/telemetry HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
        "Sec-WebSocket-Version: 13\r\n\r\n"
    )
    slow.sendall(upgrade.encode())
    assert slow.recv(12) == b"HTTP/1.1 101"
    url = f"{shared_server.ws_url}/api/v1/ws/telemetry"
    with slow, connect(url, open_timeout=10) as fast:
        seqs: list[int] = []
        deadline = time.monotonic() + 60.0
        dropped = 0
        while dropped == 0:
            assert time.monotonic() < deadline, "the slow client never lost a message in 60 s"
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                seqs += [s["seq"] for s in json.loads(fast.recv(timeout=5.0))["samples"]]
            stats = api.get("/telemetry/clients").json()["clients"]
            dropped = max(c["dropped"] for c in stats)
        assert min(c["dropped"] for c in stats) == 0, f"the fast client lost messages: {stats}"
        assert max(c["queued"] for c in stats) <= 200, stats
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "the fast client saw a gap"
    state = api.get("/state").json()
    assert state["mode"] != "fault", state
