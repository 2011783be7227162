from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from backend.api.deps import AuthDep, ClientDep, ServiceDep
from backend.api.schemas import ConfigPatch

router = APIRouter(tags=["config"])


@router.get("/config")
def get_config(service: ServiceDep) -> dict[str, Any]:
    return service.config()


@router.patch("/config", dependencies=[AuthDep])
def patch_config(body: ConfigPatch, service: ServiceDep, client: ClientDep) -> dict[str, Any]:
    """Soft limits, tolerance, move timeout, following-error limit, controller tuning."""
    return service.update_config(client, body.model_dump(exclude_none=True))
