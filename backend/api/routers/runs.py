from __future__ import annotations

import os
import re
from collections.abc import Iterator
from pathlib import Path as PathType
from typing import Any

from fastapi import APIRouter, HTTPException, Path, Query, status
from fastapi.responses import StreamingResponse

from backend.api.deps import AxisDep, ReadDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import PastMove, RunInfo
from backend.runtime.store import MAX_PAGE, MoveQuery, RunQuery

router = APIRouter(tags=["runs"])
files = APIRouter(tags=["runs"])  # a run's data, by its id (of whichever axis)
RUN_ID = re.compile(r"^[0-9]{8}-[0-9]{6}-[0-9]{3,}$")


@router.get("/runs", dependencies=[ReadDep], response_model=list[RunInfo], responses=responses(422))
def runs(
    service: ServiceDep,
    axis: AxisDep,
    status_: str | None = Query(
        None,
        alias="status",
        pattern="^(recording|complete|interrupted)$",
        description="only runs in this status",
    ),
    since: float | None = Query(
        None, ge=0.0, le=1e11, description="started at or after, s since epoch"
    ),
    until: float | None = Query(
        None, ge=0.0, le=1e11, description="started before, s since the epoch"
    ),
    limit: int = Query(1000, ge=1, le=MAX_PAGE, description="at most this many"),
    offset: int = Query(0, ge=0, le=10**9, description="skip this many (paging)"),
) -> list[dict[str, Any]]:
    """Recorded motion (of every axis, or of the axis in the path), oldest first: "recording"
    while it is, "complete", or "interrupted" (the server stopped before the run ended: a
    crash or a kill; so marked at the next start)."""
    return service.runs(RunQuery(axis, status_, since, until, limit, offset))


@router.get(
    "/moves", dependencies=[ReadDep], response_model=list[PastMove], responses=responses(422)
)
def past_moves(
    service: ServiceDep,
    axis: AxisDep,
    status_: str | None = Query(
        None,
        alias="status",
        pattern="^(settled|stopped|failed|superseded)$",
        description="the outcome",
    ),
    since: float | None = Query(
        None, ge=0.0, le=1e11, description="received at or after, s since epoch"
    ),
    until: float | None = Query(
        None, ge=0.0, le=1e11, description="received before, s since the epoch"
    ),
    target_min_um: float | None = Query(
        None, ge=-1e6, le=1e6, description="target at or above, um"
    ),
    target_max_um: float | None = Query(
        None, ge=-1e6, le=1e6, description="target at or below, um"
    ),
    settle_min_s: float | None = Query(None, ge=0.0, le=1e6, description="settled in >= s"),
    settle_max_s: float | None = Query(None, ge=0.0, le=1e6, description="settled in <= s"),
    limit: int = Query(100, ge=1, le=MAX_PAGE, description="at most this many"),
    offset: int = Query(0, ge=0, le=10**9, description="skip this many (paging)"),
) -> list[dict[str, Any]]:
    """Finished moves with their metrics (of every axis, or of the axis in the path), oldest
    first, kept across restarts: e.g. `?target_min_um=399&target_max_um=401&settle_min_s=0.3
    &since=...` for every move to 400 um since then that took longer than 0.3 s."""
    return service.past_moves(
        MoveQuery(
            axis,
            status_,
            since,
            until,
            target_min_um,
            target_max_um,
            settle_min_s,
            settle_max_s,
            limit,
            offset,
        )
    )


@files.get(
    "/runs/{run_id}/telemetry.csv",
    dependencies=[ReadDep],
    response_class=StreamingResponse,
    responses={
        **responses(404, 422),
        200: {
            "description": "The run's 1 kHz telemetry, one row per sample (while it records:"
            " the rows written so far)",
            "content": {"text/csv": {"schema": {"type": "string"}}},
        },
    },
)
def telemetry_csv(service: ServiceDep, run_id: str = Path(max_length=64)) -> StreamingResponse:
    if not RUN_ID.match(run_id):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no run {run_id!r}")
    path = service.data_dir / "runs" / run_id / "telemetry.csv"
    try:
        size = whole_rows(path)
    except FileNotFoundError:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no run {run_id!r}") from None
    return StreamingResponse(
        _read(path, size),
        media_type="text/csv",
        headers={
            "Content-Length": str(size),
            "Content-Disposition": f'attachment; filename="{run_id}.csv"',
        },
    )


CHUNK = 256 * 1024


def whole_rows(path: PathType) -> int:
    """The bytes of the file up to its last complete row: a run still recording grows while it
    is sent, and its last row may be half written."""
    with path.open("rb") as f:
        size = f.seek(0, os.SEEK_END)
        start = max(0, size - CHUNK)
        f.seek(start)
        tail = f.read(size - start)
    end = tail.rfind(b"\n")
    return start + end + 1 if end >= 0 else 0


def _read(path: PathType, size: int) -> Iterator[bytes]:
    """The first size bytes, in chunks (starlette runs this iterator in a worker thread)."""
    with path.open("rb") as f:
        left = size
        while left > 0:
            chunk = f.read(min(CHUNK, left))
            if not chunk:
                return
            left -= len(chunk)
            yield chunk
