"""Continuous jog over HTTP and the hold-to-jog WebSocket (with Stop and E-STOP on it too)."""

from __future__ import annotations

from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status
from pydantic import ValidationError

from backend.api.deps import AuthDep, AxisDep, CallerDep, ServiceDep, client_name, ws_token_ok
from backend.api.errors import responses
from backend.api.schemas import JogVelocity, Status
from backend.api.wsinput import receive_json
from backend.runtime.lease import Caller
from backend.runtime.service import InvalidInput, JogEnded, Refused

router = APIRouter(tags=["jog"])


@router.post(
    "/jog/continuous",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[AuthDep],
    response_model=Status,
    responses=responses(409, 422),
)
def jog_continuous(
    body: JogVelocity, service: ServiceDep, caller: CallerDep, axis: AxisDep
) -> dict[str, str]:
    """Jog at velocity_um_s; it stops by itself unless renewed within 0.5 s."""
    service.jog_velocity(caller, body.velocity_um_s, axis)
    return {"status": "jogging" if body.velocity_um_s else "stopping"}


@router.post(
    "/jog/stop",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[AuthDep],
    response_model=Status,
    responses=responses(),
)
def jog_stop(service: ServiceDep, caller: CallerDep, axis: AxisDep) -> dict[str, str]:
    """End a continuous jog (any client: a stop)."""
    service.jog_stop(caller, axis)
    return {"status": "stopping"}


@router.websocket("/ws/jog")
async def jog_socket(websocket: WebSocket) -> None:
    """Hold-to-jog: send {"velocity_um_s": v} at least every 0.5 s; the jog stops when the
    messages stop or the socket closes. {"command": "stop"} and {"command": "estop"} work for
    anyone, lease or not. Replies {"ok": true} (with "lease_token" when the lease was taken)
    or {"error": "..."}; a Stop or E-STOP from anyone ends the hold, and later renewals on the
    socket are refused with {"error": ..., "ended": true}. Query: token (the console's), lease
    (the lease token), client (a display name), axis (the axis it jogs: the first by default;
    also at /api/v1/axes/{axis}/ws/jog). Binary, oversized or malformed frames close the socket with
    1003, 1009 or 1007 and the reason."""
    service = websocket.app.state.console
    params = websocket.query_params
    if not ws_token_ok(websocket):
        await websocket.close(code=4401, reason="missing or wrong token")
        return
    axis = websocket.path_params.get("axis") or params.get("axis") or None
    if axis is not None and axis not in service.axes:
        await websocket.accept()  # first, so that the client reads the close's reason
        await websocket.close(code=4404, reason=f"no axis {axis[:16]!r}")
        return
    peer = websocket.client.host if websocket.client else "unknown"
    name, _ = client_name(params.get("client"), f"ws@{peer}")
    granted: list[str] = []
    caller = Caller(name, params.get("lease") or None, granted.append)
    halts: int | None = None  # the axis's stop count when this hold began
    await websocket.accept()
    try:
        while True:
            data = await receive_json(websocket)
            if data is None:
                return
            command = data.get("command") if isinstance(data, dict) else None
            if command == "estop":
                service.estop(caller)
                await websocket.send_json({"ok": True})
                continue
            if command == "stop":
                service.stop(caller, axis)
                await websocket.send_json({"ok": True})
                continue
            try:
                body = JogVelocity.model_validate(data)
                if halts is None:
                    halts = service.halts(axis)
                service.jog_velocity(caller, body.velocity_um_s, axis, since_halts=halts)
            except JogEnded as exc:
                await websocket.send_json({"error": str(exc), "ended": True})
                continue
            except (ValidationError, InvalidInput, Refused) as exc:
                await websocket.send_json({"error": str(exc)})
                continue
            reply: dict[str, object] = {"ok": True}
            if granted:
                reply["lease_token"] = granted.pop()
            await websocket.send_json(reply)
    except WebSocketDisconnect:
        pass
    finally:
        service.jog_stop(caller, axis)
