from __future__ import annotations

from typing import Any

from fastapi import APIRouter, status

from backend.api.deps import AuthDep, ClientDep, ServiceDep

router = APIRouter(tags=["motion"])


@router.post("/stop", status_code=status.HTTP_202_ACCEPTED, dependencies=[AuthDep])
def stop(service: ServiceDep, client: ClientDep) -> dict[str, str]:
    """Halt and hold where the table can come to rest. Any client may stop the stage."""
    service.stop(client)
    return {"status": "stopping"}


@router.post("/estop", status_code=status.HTTP_202_ACCEPTED, dependencies=[AuthDep])
def estop(service: ServiceDep, client: ClientDep) -> dict[str, str]:
    """Both drives to zero, latched until reset. Any client may e-stop the stage."""
    service.estop(client)
    return {"status": "estop"}


@router.post("/reset", status_code=status.HTTP_202_ACCEPTED, dependencies=[AuthDep])
def reset(service: ServiceDep, client: ClientDep) -> dict[str, Any]:
    """Clear a fault or an e-stop; the stage comes back idle (or jogs back into the sensor's
    range). 409 with the reason if the stage still reports the fault."""
    return service.reset(client)
