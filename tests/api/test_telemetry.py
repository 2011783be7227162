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

from tests.api.conftest import MODES, TOLERANCE_UM, Server, get_state, move, wait_for_move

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
            assert set(message) == {"axis", "samples"} and message["axis"] == "x"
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


def _frames(data: bytes) -> list[tuple[int, bytes]]:
    """The (opcode, payload) of each whole server frame (unmasked) in data."""
    frames, i = [], 0
    while i + 2 <= len(data):
        opcode, length, i = data[i] & 0x0F, data[i + 1] & 0x7F, i + 2
        if length == 126:
            length, i = int.from_bytes(data[i : i + 2], "big"), i + 2
        elif length == 127:
            length, i = int.from_bytes(data[i : i + 8], "big"), i + 8
        if i + length > len(data):
            break
        frames.append((opcode, data[i : i + length]))
        i += length
    return frames


def test_a_reader_that_stops_reading_is_closed_and_a_fast_one_misses_nothing(
    api: httpx.Client, shared_server: Server
) -> None:
    """A client that stops reading (and acknowledges nothing) is closed by the server within
    a few seconds, with a close code and reason waiting at the end of what it had been sent;
    a client that keeps up beside it receives every sample, without a gap."""
    stuck = socket.create_connection(("127.0.0.1", shared_server.port), timeout=10)
    stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 * 1024)
    key = base64.b64encode(os.urandom(16)).decode()
    upgrade = (
        "GET /api/v1/ws/telemetry HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
        "Sec-WebSocket-Version: 13\r\n\r\n"
    )
    stuck.sendall(upgrade.encode())
    url = f"{shared_server.ws_url}/api/v1/ws/telemetry"
    with stuck, connect(url, open_timeout=10) as fast:
        seqs: list[int] = []
        started = time.monotonic()
        while True:
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                message = json.loads(fast.recv(timeout=5.0))
                assert "dropped" not in message
                seqs += [s["seq"] for s in message["samples"]]
            clients = api.get("/telemetry/clients").json()["clients"]
            if len(clients) == 1:
                break
            assert time.monotonic() - started < 8.0, f"the stuck client still served: {clients}"
        closed_after = time.monotonic() - started
        assert clients[0]["dropped"] == 0, clients
        # What the stuck client finds when it reads again: samples, then the close.
        stuck.settimeout(5.0)
        data = b""
        while chunk := stuck.recv(1 << 20):
            data += chunk
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "the fast client saw a gap"
    assert closed_after < 6.0, closed_after
    frames = _frames(data.split(b"\r\n\r\n", 1)[1])
    assert frames[-1][0] == 0x8, "no close frame"
    code = int.from_bytes(frames[-1][1][:2], "big")
    reason = frames[-1][1][2:].decode()
    assert code in (1008, 1011) and reason, (code, reason)
    assert get_state(api)["mode"] != "fault"


def test_a_slow_reader_that_acknowledges_gets_fresh_samples_and_counts_of_the_rest(
    api: httpx.Client, shared_server: Server
) -> None:
    """Acknowledging (?ack=1, and {"ack": seq} before reading on): each message holds every
    sample since the last one read, up to 2 s; beyond that the oldest are dropped and counted.
    The newest sample is always fresh, and seq, dropped and samples account for every one."""
    url = f"{shared_server.ws_url}/api/v1/ws/telemetry?ack=1"
    with connect(url, open_timeout=10) as ws:
        last = json.loads(ws.recv(timeout=5.0))["samples"][-1]["seq"]
        for pause_s, expect_dropped in ((0.3, False), (0.6, False), (3.5, True), (0.3, False)):
            time.sleep(pause_s)  # slow work, while telemetry comes
            # The stage's time when the acknowledgement left: the message it asks for is made
            # after that (read after the message, the time also held this client's parsing of
            # up to 2,000 samples, over 0.15 s beside the suite).
            acked_s = get_state(api)["time_s"]
            ws.send(json.dumps({"ack": last}))
            message = json.loads(ws.recv(timeout=5.0))
            samples = message["samples"]
            seqs = [s["seq"] for s in samples]
            dropped = message.get("dropped", 0)
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
            assert seqs[0] == last + 1 + dropped, (last, dropped, seqs[0])
            assert (dropped > 0) == expect_dropped, (pause_s, dropped)
            assert len(samples) <= 2100  # 2 s at 1 kHz, and one publication
            assert acked_s - samples[-1]["t_s"] < 0.15, "a stale sample after an acknowledgement"
            last = seqs[-1]
        clients = api.get("/telemetry/clients").json()["clients"]
        assert [c["acknowledging"] for c in clients] == [True]
        assert clients[0]["dropped"] > 1000
