from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from backend.api.deps import ServiceDep
from backend.api.schemas import State

router = APIRouter(tags=["state"])


@router.get("/state", response_model=State)
def state(service: ServiceDep) -> dict[str, Any]:
    """The latest 1 kHz sample: mode, position, target, error, drives, fault, stage time."""
    return service.state()
