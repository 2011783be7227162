from __future__ import annotations

import json

from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status
from pydantic import ValidationError

from backend.api.deps import AuthDep, ClientDep, ServiceDep
from backend.api.schemas import JogVelocity
from backend.runtime.service import InvalidInput, Refused

router = APIRouter(tags=["jog"])


@router.post("/jog/continuous", status_code=status.HTTP_202_ACCEPTED, dependencies=[AuthDep])
def jog_continuous(body: JogVelocity, service: ServiceDep, client: ClientDep) -> dict[str, str]:
    """Jog at velocity_um_s; it stops by itself unless renewed within 0.5 s."""
    service.jog_velocity(client, body.velocity_um_s)
    return {"status": "jogging" if body.velocity_um_s else "stopping"}


@router.post("/jog/stop", status_code=status.HTTP_202_ACCEPTED, dependencies=[AuthDep])
def jog_stop(service: ServiceDep, client: ClientDep) -> dict[str, str]:
    service.jog_stop(client)
    return {"status": "stopping"}


@router.websocket("/ws/jog")
async def jog_socket(websocket: WebSocket) -> None:
    """Hold-to-jog: send {"velocity_um_s": v} at least every 0.5 s; the jog stops when the
    messages stop or the socket closes. Replies {"ok": true} or {"error": "..."}."""
    service = websocket.app.state.console
    token = websocket.app.state.token
    given = websocket.query_params.get("token")
    if token is not None and given != token:
        await websocket.close(code=4401, reason="missing or wrong token")
        return
    client = (
        websocket.query_params.get("client") or f"ws@{websocket.client.host}"
        if websocket.client
        else "ws"
    )
    await websocket.accept()
    try:
        while True:
            text = await websocket.receive_text()
            try:
                body = JogVelocity.model_validate(json.loads(text))
                service.jog_velocity(client, body.velocity_um_s)
                await websocket.send_json({"ok": True})
            except (ValidationError, json.JSONDecodeError, InvalidInput, Refused) as exc:
                await websocket.send_json({"error": str(exc)})
    except WebSocketDisconnect:
        pass
    finally:
        service.jog_stop(client)
