from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from backend.api.deps import AuthDep, ClientDep, ServiceDep

router = APIRouter(tags=["lease"])


@router.get("/lease")
def lease(service: ServiceDep) -> dict[str, Any]:
    """Who holds control. Others may watch; their commands get 409 naming the holder."""
    return service.lease_info()


@router.post("/lease", dependencies=[AuthDep])
def acquire(service: ServiceDep, client: ClientDep) -> dict[str, Any]:
    return service.acquire(client)


@router.delete("/lease", dependencies=[AuthDep])
def release(service: ServiceDep, client: ClientDep) -> dict[str, Any]:
    return service.release(client)


@router.post("/lease/takeover", dependencies=[AuthDep])
def takeover(service: ServiceDep, client: ClientDep) -> dict[str, Any]:
    """Take control from whoever holds it (recorded in the audit log)."""
    return service.acquire(client, takeover=True)
