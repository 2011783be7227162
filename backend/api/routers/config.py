"""An axis's limits and choices."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from backend.api.deps import AuthDep, AxisDep, CallerDep, ReadDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import ConfigPatch, ConfigView

router = APIRouter(tags=["config"])


@router.get("/config", dependencies=[ReadDep], response_model=ConfigView, responses=responses())
def get_config(service: ServiceDep, axis: AxisDep) -> dict[str, Any]:
    return service.config(axis)


@router.patch(
    "/config",
    dependencies=[AuthDep],
    response_model=ConfigView,
    responses=responses(409, 422, 503),
)
def patch_config(
    body: ConfigPatch, service: ServiceDep, caller: CallerDep, axis: AxisDep
) -> dict[str, Any]:
    """Soft limits, tolerance, move timeout, following-error limit, controller. Limits apply
    at once: narrowed limits that exclude where the stage rests, or the target of the move
    under way, are refused (409, saying which); stop the move first. The controller changes
    only at rest."""
    return service.update_config(caller, body.model_dump(exclude_none=True), axis)
