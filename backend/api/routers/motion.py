"""Stop, E-STOP and Reset. Stop and E-STOP take no body and no lease, and no header can refuse
them: only the bearer token (when one is set) stands before them."""

from __future__ import annotations

from fastapi import APIRouter, status
from pydantic import BaseModel

from backend.api.deps import AuthDep, AxisDep, CallerDep, ServiceDep
from backend.api.errors import responses
from backend.records import Mode

router = APIRouter(tags=["motion"])
estop_router = APIRouter(tags=["motion"])  # of the console: E-STOP stops every axis


class Accepted(BaseModel):
    status: str


class ResetResult(BaseModel):
    status: Mode


@router.post(
    "/stop",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[AuthDep],
    response_model=Accepted,
    responses=responses(),
)
def stop(service: ServiceDep, caller: CallerDep, axis: AxisDep) -> dict[str, str]:
    """Halt and hold where the table can come to rest: every axis (/api/v1/stop), or one
    (/api/v1/axes/{axis}/stop). Any client may stop the stage; the request's headers and
    body are never judged (a malformed one is logged)."""
    service.stop(caller, axis)
    return {"status": "stopping"}


@estop_router.post(
    "/estop",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[AuthDep],
    response_model=Accepted,
    responses=responses(),
)
def estop(service: ServiceDep, caller: CallerDep) -> dict[str, str]:
    """Both drives of every axis to zero, latched until reset. Any client may e-stop; the
    request's headers and body are never judged. Forced within 50 ms if a loop is hung."""
    service.estop(caller)
    return {"status": "estop"}


@router.post(
    "/reset",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[AuthDep],
    response_model=ResetResult,
    responses=responses(409, 503),
)
def reset(service: ServiceDep, caller: CallerDep, axis: AxisDep) -> dict[str, str]:
    """Clear a fault or an e-stop of every axis (/api/v1/reset) or of one: the stage comes
    back idle (or jogs back into the sensor's range). 409 with the reason when the stage
    still reports the fault."""
    return service.reset(caller, axis)
