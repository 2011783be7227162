from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect

from backend.api.hub import TelemetryHub

router = APIRouter(tags=["telemetry"])


@router.websocket("/ws/telemetry")
async def telemetry(websocket: WebSocket) -> None:
    """{"samples": [{"seq", "t_s", "position_um", "target_um", "vcm_voltage_v",
    "pzt_voltage_v", "mode"}, ...]} about 40 times a second; seq rises by one per sample."""
    hub: TelemetryHub = websocket.app.state.hub
    await websocket.accept()
    sub = hub.subscribe()
    try:
        while True:
            payload = await sub.queue.get()
            await websocket.send_text(payload)
            sub.sent += 1
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.unsubscribe(sub)


@router.get("/telemetry/clients")
def clients(request: Request) -> dict[str, Any]:
    """Per-client delivery: messages sent, dropped (oldest first, when a client fell behind)."""
    hub: TelemetryHub = request.app.state.hub
    return {
        "messages_published": hub.messages,
        "clients": [
            {"sent": s.sent, "dropped": s.dropped, "queued": s.queue.qsize()}
            for s in hub.subscribers
        ],
    }
