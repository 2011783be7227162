from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from backend.api.deps import AxisDep, ReadDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import State

router = APIRouter(tags=["state"])


@router.get("/state", dependencies=[ReadDep], response_model=State, responses=responses())
def state(service: ServiceDep, axis: AxisDep) -> dict[str, Any]:
    """The latest 1 kHz sample: mode, position, target, error, drives, fault, stage time. Valid
    in every mode: unknown numbers are null."""
    return service.state(axis)


@router.get("/diagnostics", dependencies=[ReadDep], responses=responses())
def diagnostics(service: ServiceDep, axis: AxisDep) -> dict[str, Any]:
    """The control loop's timing and health: lateness of each exchange behind its deadline,
    overruns, exchanges that brought more than one reading (a late host), the real-time
    priority the loop process got, the board's link; samples the recorder missed."""
    return service.diagnostics(axis)
