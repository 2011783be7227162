"""Moves: absolute or relative, a tweak, and a move's record."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Path, status

from backend.api.deps import AuthDep, AxisDep, CallerDep, ReadDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import (
    CoordinatedMoveRequest,
    CoordinatedMoveView,
    JogStep,
    MoveAccepted,
    MoveRequest,
    MoveView,
)

router = APIRouter(tags=["moves"])
coordinated = APIRouter(tags=["moves"])  # of the console, not of one axis
MoveId = Path(max_length=64, description="as POST /move returned it")
# The move a 202 started, for generated clients and stateful fuzzers: its record is here.
FOLLOW: dict[int | str, dict[str, Any]] = {
    202: {
        "links": {
            "GetMove": {
                "operationId": "get_move",
                "parameters": {"move_id": "$response.body#/move_id"},
            }
        }
    }
}


@router.post(
    "/move",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=MoveAccepted,
    dependencies=[AuthDep],
    responses={**responses(409, 422), **FOLLOW},
)
def move(
    body: MoveRequest, service: ServiceDep, caller: CallerDep, axis: AxisDep
) -> dict[str, str]:
    """Move to target_um, or by by_um from the current target. Returns at once with a move_id.
    422 when the target lies outside the soft limits (PATCH /config sets them)."""
    record = service.move(caller, body.target_um, body.by_um, axis_name=axis)
    return {"move_id": record.move_id}


@router.post(
    "/jog",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=MoveAccepted,
    dependencies=[AuthDep],
    responses={**responses(409, 422), **FOLLOW},
)
def jog_step(
    body: JogStep, service: ServiceDep, caller: CallerDep, axis: AxisDep
) -> dict[str, str]:
    """A tweak: a relative move of step_um (the soft limits apply)."""
    record = service.move(caller, None, body.step_um, field="step_um", axis_name=axis)
    return {"move_id": record.move_id}


@router.get(
    "/moves/{move_id}",
    operation_id="get_move",
    dependencies=[ReadDep],
    response_model=MoveView | CoordinatedMoveView,
    responses=responses(404, 422),
)
def get_move(service: ServiceDep, axis: AxisDep, move_id: str = MoveId) -> dict[str, Any]:
    """A move's status and, once finished, its metrics (settle_s, final_error_nm, ...). A
    coordinated move (POST /moves) has its status over every axis, each axis's move under
    `axes`, and `all_settled_s`: from the common start until the last axis settled."""
    group = service.groups.get(move_id) if axis is None else None
    if group is not None:
        return group.as_dict()
    record = service.move_record(move_id, axis)
    if record is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no move {move_id!r}")
    return record.as_dict()


@coordinated.post(
    "/moves",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=MoveAccepted,
    dependencies=[AuthDep],
    responses={**responses(409, 422), **FOLLOW},
)
def move_all(
    body: CoordinatedMoveRequest, service: ServiceDep, caller: CallerDep
) -> dict[str, str]:
    """A coordinated move: each axis named in targets_um to its target, every one starting
    at the same tick (about 20 ms after the answer). Every target (soft limits) and every
    axis's state is checked before any axis moves: a refusal moves nothing."""
    group = service.move_all(caller, body.targets_um)
    return {"move_id": group.move_id}
