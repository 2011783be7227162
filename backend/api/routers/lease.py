"""The control lease: who commands. Taking it gives a lease token that commands carry in the
X-Lease-Token header; the first command while nobody holds control takes it and gets the token
in that header of its answer."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from backend.api.deps import AuthDep, CallerDep, ReadDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import LeaseGranted, LeaseView

router = APIRouter(tags=["lease"])


@router.get("/lease", dependencies=[ReadDep], response_model=LeaseView, responses=responses())
def lease(service: ServiceDep, caller: CallerDep) -> dict[str, Any]:
    """Who holds control and since when, and whether it is you (your X-Lease-Token). Others
    may watch; their commands get 409 naming the holder."""
    return service.lease_info(caller)


@router.post(
    "/lease", dependencies=[AuthDep], response_model=LeaseGranted, responses=responses(409)
)
def acquire(service: ServiceDep, caller: CallerDep) -> dict[str, Any]:
    """Take control while nobody holds it (or renew it, with the token)."""
    return service.acquire(caller)


@router.delete("/lease", dependencies=[AuthDep], response_model=LeaseView, responses=responses(409))
def release(service: ServiceDep, caller: CallerDep) -> dict[str, Any]:
    """Give control back (the holder only: its token)."""
    return service.release(caller)


@router.post(
    "/lease/takeover", dependencies=[AuthDep], response_model=LeaseGranted, responses=responses()
)
def takeover(service: ServiceDep, caller: CallerDep) -> dict[str, Any]:
    """Take control from whoever holds it (recorded in the audit log); their token lapses."""
    return service.acquire(caller, takeover=True)
