from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from backend.api.deps import AuthDep, ClientDep, ServiceDep
from backend.api.schemas import FaultRequest
from backend.runtime.service import ConsoleService

router = APIRouter(tags=["simulator"])


@router.post("/sim/faults", status_code=status.HTTP_202_ACCEPTED, dependencies=[AuthDep])
def inject(body: FaultRequest, service: ServiceDep, client: ClientDep) -> dict[str, str]:
    """Make the simulated stage report a fault (tests and demos); 404 on a real stage."""
    if not _can_inject(service):
        raise HTTPException(status.HTTP_404_NOT_FOUND, "fault injection needs the simulator")
    service.inject_fault(client, body.fault)
    return {"status": "injected"}


@router.delete("/sim/faults", dependencies=[AuthDep])
def clear(service: ServiceDep, client: ClientDep) -> dict[str, str]:
    if not _can_inject(service):
        raise HTTPException(status.HTTP_404_NOT_FOUND, "fault injection needs the simulator")
    service.clear_faults(client)
    return {"status": "cleared"}


def _can_inject(service: ConsoleService) -> bool:
    """The simulator, or the emulated board (which takes the same faults over the link)."""
    ready = service.first.ready
    return ready is not None and (ready.stage_name in ("simulator", "device"))
