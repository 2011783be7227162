"""Live telemetry over a WebSocket, and who is reading it."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect

from backend.api.deps import ReadDep, ws_token_ok
from backend.api.errors import responses
from backend.api.hub import BOUND_S, Subscriber, TelemetryHub
from backend.api.schemas import TelemetryClients
from backend.api.wsinput import POLICY_VIOLATION, receive_json

router = APIRouter(tags=["telemetry"])


@router.websocket("/ws/telemetry")
async def telemetry(websocket: WebSocket) -> None:
    """{"samples": [{"seq", "t_s", "target_um", "position_um", "vcm_voltage_v", "pzt_voltage_v",
    "coil_current_a", "mode", "u_eq_v", "delta_u_v"}, ...], "dropped": N} about 40 times a
    second; seq rises by one per sample; "dropped" (when present) counts the samples this
    client was not sent. Connect with ?ack=1 and send {"ack": seq} when you want the next
    message, to get only fresh data at your own pace (see backend.api.hub). With a token and
    no --public-read: the Authorization header, or ?token=..."""
    app = websocket.app
    if not app.state.public_read and not ws_token_ok(websocket):
        await websocket.close(code=4401, reason="missing or wrong token")
        return
    hub: TelemetryHub = app.state.hub
    await websocket.accept()
    sub = hub.subscribe(acking=websocket.query_params.get("ack") == "1")
    reader = asyncio.create_task(_acks(websocket, sub))
    try:
        await _send(websocket, sub, reader)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.unsubscribe(sub)
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
            await reader


async def _send(websocket: WebSocket, sub: Subscriber, reader: asyncio.Task[None]) -> None:
    while not reader.done():
        if not sub.ready:
            sub.wake.clear()
            await sub.wake.wait()
            continue
        try:
            await asyncio.wait_for(websocket.send_text(sub.take()), BOUND_S)
        except TimeoutError:
            with contextlib.suppress(TimeoutError, RuntimeError, WebSocketDisconnect):
                await asyncio.wait_for(
                    websocket.close(
                        POLICY_VIOLATION,
                        f"telemetry reader took nothing for {BOUND_S:g} s: acknowledge "
                        '({"ack": seq}) to be sent only fresh samples',
                    ),
                    1.0,
                )
            return
        sub.sent += 1


async def _acks(websocket: WebSocket, sub: Subscriber) -> None:
    """What the client sends: {"ack": seq}. Anything else is ignored; a frame that breaks
    the rules closes the socket (wsinput)."""
    while True:
        data = await receive_json(websocket)
        if data is None:
            return
        seq = data.get("ack") if isinstance(data, dict) else None
        if isinstance(seq, int) and not isinstance(seq, bool):
            sub.ack(seq)


@router.get(
    "/telemetry/clients",
    dependencies=[ReadDep],
    response_model=TelemetryClients,
    responses=responses(),
)
def clients(request: Request) -> dict[str, Any]:
    """Per-client delivery: messages sent, samples dropped (never sent to it, because it fell
    behind), whether it acknowledges, how long its last acknowledgement took."""
    hub: TelemetryHub = request.app.state.hub
    return {
        "messages_published": hub.messages,
        "clients": [
            {
                "sent": s.sent,
                "dropped": s.dropped,
                "queued": len(s.pending),
                "acknowledging": s.acking,
                "ack_lag_ms": round(s.ack_lag_s * 1e3, 1),
            }
            for s in hub.subscribers
        ],
    }
