from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from backend.api.deps import AuthDep, AxisDep, CallerDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import FaultRequest, Status
from backend.runtime.service import ConsoleService

router = APIRouter(tags=["simulator"])


@router.post(
    "/sim/faults",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[AuthDep],
    response_model=Status,
    responses=responses(404, 422),
)
def inject(
    body: FaultRequest, service: ServiceDep, caller: CallerDep, axis: AxisDep
) -> dict[str, str]:
    """Make the simulated stage (or the emulated board) report a fault, for tests and demos;
    404 where the stage has no fault injection."""
    if not _can_inject(service, axis):
        raise HTTPException(status.HTTP_404_NOT_FOUND, "fault injection needs the simulator")
    service.inject_fault(caller, body.fault, axis)
    return {"status": "injected"}


@router.delete(
    "/sim/faults", dependencies=[AuthDep], response_model=Status, responses=responses(404)
)
def clear(service: ServiceDep, caller: CallerDep, axis: AxisDep) -> dict[str, str]:
    """End every injected fault (a reset then clears the latched fault)."""
    if not _can_inject(service, axis):
        raise HTTPException(status.HTTP_404_NOT_FOUND, "fault injection needs the simulator")
    service.clear_faults(caller, axis)
    return {"status": "cleared"}


def _can_inject(service: ConsoleService, axis: str | None) -> bool:
    """The simulator, or the emulated board (which takes the same faults over the link)."""
    ready = service.axis(axis).ready
    return ready is not None and ready.stage_name in ("simulator", "device")
