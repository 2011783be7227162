from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from backend.api.deps import AuthDep, ClientDep, ServiceDep
from backend.api.schemas import FaultRequest

router = APIRouter(tags=["simulator"])


@router.post("/sim/faults", status_code=status.HTTP_202_ACCEPTED, dependencies=[AuthDep])
def inject(body: FaultRequest, service: ServiceDep, client: ClientDep) -> dict[str, str]:
    """Make the simulated stage report a fault (tests and demos); 404 on a real stage."""
    if not hasattr(service.stage, "inject"):
        raise HTTPException(status.HTTP_404_NOT_FOUND, "fault injection needs the simulator")
    service.inject_fault(client, body.fault)
    return {"status": "injected"}


@router.delete("/sim/faults", dependencies=[AuthDep])
def clear(service: ServiceDep, client: ClientDep) -> dict[str, str]:
    clear_faults = getattr(service.stage, "clear_faults", None)
    if clear_faults is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "fault injection needs the simulator")
    clear_faults()
    service.audit.record(client, "clear faults", "ok")
    return {"status": "cleared"}
