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
    """{"axis": "x", "samples": [{"seq", "t_s", "target_um", "position_um", "vcm_voltage_v",
    "pzt_voltage_v", "coil_current_a", "mode", "u_eq_v", "delta_u_v"}, ...], "dropped": N}
    about 40 times a second per axis; seq rises by one per sample of that axis; "dropped"
    (when present) counts the samples this client was not sent. Every axis by default;
    ?axes=x,y for some. Connect with ?ack=1 and send {"ack": seq, "axis": "x"} when you want
    that axis's next message, to get only fresh data at your own pace (see backend.api.hub;
    "axis" may be left out with one axis). With a token and no --public-read: the
    Authorization header, or ?token=..."""
    app = websocket.app
    if not app.state.public_read and not ws_token_ok(websocket):
        await websocket.close(code=4401, reason="missing or wrong token")
        return
    hub: TelemetryHub = app.state.hub
    asked = websocket.query_params.get("axes")
    names = list(hub.rings) if not asked else [a for a in asked.split(",") if a]
    unknown = [a for a in names if a not in hub.rings]
    await websocket.accept()
    if unknown or not names:  # accepted first, so that the client reads the close's reason
        await websocket.close(
            code=4404, reason=f"no axis {unknown[0][:16]!r}" if unknown else "no axes asked"
        )
        return
    acking = websocket.query_params.get("ack") == "1"
    wake = asyncio.Event()
    subs = {name: hub.subscribe(name, acking, wake) for name in dict.fromkeys(names)}
    reader = asyncio.create_task(_acks(websocket, subs))
    try:
        await _send(websocket, list(subs.values()), wake, reader)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        for sub in subs.values():
            hub.unsubscribe(sub)
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
            await reader


async def _send(
    websocket: WebSocket, subs: list[Subscriber], wake: asyncio.Event, reader: asyncio.Task[None]
) -> None:
    while not reader.done():
        sub = next((s for s in subs if s.ready), None)
        if sub is None:
            wake.clear()
            await wake.wait()
            continue
        # The axis sent longest ago goes next, so that one busy axis cannot starve another.
        subs.remove(sub)
        subs.append(sub)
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


async def _acks(websocket: WebSocket, subs: dict[str, Subscriber]) -> None:
    """What the client sends: {"ack": seq, "axis": name}. Without "axis" (a client written
    for one axis) it acknowledges what is in flight on every axis it reads. Anything else is
    ignored; a frame that breaks the rules closes the socket (wsinput)."""
    while True:
        data = await receive_json(websocket)
        if data is None:
            return
        if not isinstance(data, dict):
            continue
        seq, axis = data.get("ack"), data.get("axis")
        if not isinstance(seq, int) or isinstance(seq, bool):
            continue
        if axis is None:
            for sub in subs.values():
                sub.ack(seq if len(subs) == 1 else sub.in_flight_seq)
        elif isinstance(axis, str) and axis in subs:
            subs[axis].ack(seq)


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
                "axis": s.axis,
                "sent": s.sent,
                "dropped": s.dropped,
                "queued": len(s.pending),
                "acknowledging": s.acking,
                "ack_lag_ms": round(s.ack_lag_s * 1e3, 1),
            }
            for s in hub.subscribers
        ],
    }
