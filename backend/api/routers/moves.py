from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, status

from backend.api.deps import AuthDep, ClientDep, ServiceDep
from backend.api.schemas import JogStep, MoveAccepted, MoveRequest

router = APIRouter(tags=["moves"])


@router.post(
    "/move",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=MoveAccepted,
    dependencies=[AuthDep],
)
def move(body: MoveRequest, service: ServiceDep, client: ClientDep) -> dict[str, str]:
    """Move to target_um, or by by_um from the current target. Returns at once with a move_id."""
    record = service.move(client, body.target_um, body.by_um)
    return {"move_id": record.move_id}


@router.post(
    "/jog",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=MoveAccepted,
    dependencies=[AuthDep],
)
def jog_step(body: JogStep, service: ServiceDep, client: ClientDep) -> dict[str, str]:
    """A tweak: a relative move of step_um."""
    record = service.move(client, None, body.step_um, field="step_um")
    return {"move_id": record.move_id}


@router.get("/moves/{move_id}")
def get_move(move_id: str, service: ServiceDep) -> dict[str, Any]:
    """A move's status and, once finished, its metrics (spec/metrics.md)."""
    record = service.move_record(move_id)
    if record is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no move {move_id!r}")
    return record.as_dict()
