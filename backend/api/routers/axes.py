"""The console's axes, in the order its configuration gives them."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from backend.api.deps import ReadDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import AxisInfo

router = APIRouter(tags=["axes"])


@router.get("/axes", dependencies=[ReadDep], response_model=list[AxisInfo], responses=responses())
def axes(service: ServiceDep) -> list[dict[str, Any]]:
    """Every axis: its name, its stage, its configuration and its latest state. Everything
    of one axis is under /api/v1/axes/{axis}/; the routes without it act on the first axis
    (Stop and Reset on every axis)."""
    return [
        {
            "name": name,
            "stage": axis.stage_spec.url,
            "model": axis.model_source,
            "config": service.config(name),
            "state": service.state(name),
        }
        for name, axis in service.axes.items()
    ]
