"""Commissioning an axis from the API: a job that measures the stage and tunes its controller
to it (backend.runtime.live_commission), with its progress, its result, and Cancel."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, status

from backend.api.deps import AuthDep, AxisDep, CallerDep, ReadDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import Commission

router = APIRouter(tags=["commissioning"])


@router.post(
    "/commission",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[AuthDep],
    response_model=Commission,
    responses=responses(409),
)
def commission(service: ServiceDep, caller: CallerDep, axis: AxisDep) -> dict[str, Any]:
    """Start commissioning the axis (at rest, with the lease): experiments inside the soft
    limits (rest, breakaway each way, coil steps, PZT pulses), each fit with its uncertainty,
    then validation moves on the model before and on the measured one; the measured model is
    taken only if it is no worse. Stop, E-STOP or `POST .../commission/cancel` end it at once
    with the drives at zero and the model before in force. 409 if the axis is not at rest,
    latched, or being commissioned."""
    return service.commission(caller, axis)


@router.get("/commission", dependencies=[ReadDep], response_model=Commission, responses=responses())
def commission_view(service: ServiceDep, axis: AxisDep) -> dict[str, Any]:
    """The last commissioning of the axis: state, the experiment under way, each fit so far,
    the result and the profile written; `state: none` if none has run."""
    return service.commission_view(axis)


@router.post(
    "/commission/cancel",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[AuthDep],
    response_model=Commission,
    responses=responses(),
)
def commission_cancel(service: ServiceDep, caller: CallerDep, axis: AxisDep) -> dict[str, Any]:
    """Stop commissioning (any client, lease or not, as Stop): the drives to zero, the table
    halted and held, the model before kept."""
    return service.commission_cancel(caller, axis)
