from __future__ import annotations

import re
from typing import Any

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import FileResponse

from backend.api.deps import ServiceDep

router = APIRouter(tags=["runs"])
RUN_ID = re.compile(r"^[0-9]{8}-[0-9]{6}-[0-9]{3,}$")


@router.get("/runs")
def runs(service: ServiceDep) -> list[dict[str, Any]]:
    """Every recorded motion, oldest first; an interrupted run's status says so."""
    return service.runs()


@router.get("/runs/{run_id}/telemetry.csv")
def telemetry_csv(run_id: str, service: ServiceDep) -> FileResponse:
    if not RUN_ID.match(run_id):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no run {run_id!r}")
    path = service.data_dir / "runs" / run_id / "telemetry.csv"
    if not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no run {run_id!r}")
    return FileResponse(path, media_type="text/csv", filename=f"{run_id}.csv")
