from __future__ import annotations

import re
from pathlib import Path as PathType
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Query, status
from fastapi.responses import Response, StreamingResponse

from backend.api.deps import AxisDep, ReadDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import PastMove, RunInfo
from backend.runtime import runfiles
from backend.runtime.store.queries import MAX_PAGE, MoveQuery, RunQuery

router = APIRouter(tags=["runs"])
files = APIRouter(tags=["runs"])  # a run's data, by its id (of whichever axis)
RUN_ID = re.compile(r"^[0-9]{8}-[0-9]{6}-[0-9]{3,}$")


# The query parameters of the lists, each declared once.
Since = Annotated[
    float | None, Query(ge=0.0, le=1e11, description="at or after, s since the epoch")
]
Until = Annotated[float | None, Query(ge=0.0, le=1e11, description="before, s since the epoch")]
TargetMin = Annotated[
    float | None, Query(ge=-1e6, le=1e6, description="a move's target at or above, um")
]
TargetMax = Annotated[
    float | None, Query(ge=-1e6, le=1e6, description="a move's target at or below, um")
]
SettleMin = Annotated[float | None, Query(ge=0.0, le=1e6, description="settled in >= s")]
SettleMax = Annotated[float | None, Query(ge=0.0, le=1e6, description="settled in <= s")]
Offset = Annotated[int, Query(ge=0, le=10**9, description="skip this many (paging)")]
NewestFirst = Annotated[
    bool, Query(description="newest first (e.g. ?newest_first=true&limit=10: the last ten)")
]
OUTCOMES = "^(settled|stopped|failed|superseded)$"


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
    since: Since = None,
    until: Until = None,
    outcome: str | None = Query(None, pattern=OUTCOMES, description="a move's outcome"),
    target_min_um: TargetMin = None,
    target_max_um: TargetMax = None,
    settle_min_s: SettleMin = None,
    settle_max_s: SettleMax = None,
    limit: int = Query(1000, ge=1, le=MAX_PAGE, description="at most this many"),
    offset: Offset = 0,
    newest_first: NewestFirst = False,
) -> list[dict[str, Any]]:
    """Recorded motion (of every axis, or of the axis in the path), oldest first by start:
    "recording" while it is, "complete", or "interrupted" (the server stopped before the run
    ended: a crash or a kill; so marked at the next start). The move filters (outcome, target,
    settle time) keep the runs that recorded a move matching all of them."""
    return service.runs(
        RunQuery(
            axis,
            status_,
            since,
            until,
            outcome,
            target_min_um,
            target_max_um,
            settle_min_s,
            settle_max_s,
            limit,
            offset,
            newest_first,
        )
    )


@router.get(
    "/moves", dependencies=[ReadDep], response_model=list[PastMove], responses=responses(422)
)
def past_moves(
    service: ServiceDep,
    axis: AxisDep,
    status_: str | None = Query(None, alias="status", pattern=OUTCOMES, description="the outcome"),
    since: Since = None,
    until: Until = None,
    target_min_um: TargetMin = None,
    target_max_um: TargetMax = None,
    settle_min_s: SettleMin = None,
    settle_max_s: SettleMax = None,
    limit: int = Query(100, ge=1, le=MAX_PAGE, description="at most this many"),
    offset: Offset = 0,
    newest_first: NewestFirst = False,
) -> list[dict[str, Any]]:
    """Finished moves with their metrics (of every axis, or of the axis in the path), oldest
    first by when they were received, kept across restarts, each with the run that recorded it
    (`run_id`: its telemetry): e.g. `?target_min_um=399&target_max_um=401&settle_min_s=0.3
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
            newest_first,
        )
    )


def _run_folder(service: Any, run_id: str) -> PathType:
    """The folder of a run that has telemetry, or 404."""
    folder = service.data_dir / "runs" / run_id
    if not RUN_ID.match(run_id) or runfiles.file_of(folder) is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"no telemetry for run {run_id[:64]!r}: no such run, or retention dropped its"
            " telemetry (GET /runs says when)",
        )
    return folder


def _attachment(name: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{name}"'}


@files.get(
    "/runs/{run_id}/telemetry.csv",
    dependencies=[ReadDep],
    response_class=StreamingResponse,
    responses={
        **responses(404, 422),
        200: {
            "description": "The run's 1 kHz telemetry, one row per sample, the mode by name (while"
            " it records: the rows written so far)",
            "content": {"text/csv": {"schema": {"type": "string"}}},
        },
    },
)
def telemetry_csv(service: ServiceDep, run_id: str = Path(max_length=64)) -> StreamingResponse:
    folder = _run_folder(service, run_id)
    return StreamingResponse(  # formatted in a worker thread, a chunk at a time
        runfiles.csv_chunks(folder), media_type="text/csv", headers=_attachment(f"{run_id}.csv")
    )


@files.get(
    "/runs/{run_id}/telemetry.parquet",
    dependencies=[ReadDep],
    response_class=Response,
    responses={
        **responses(404, 422),
        200: {
            "description": "The run's 1 kHz telemetry as Parquet (the mode as its code; each"
            " column's unit in its field metadata); while it records, the samples written so far",
            "content": {"application/vnd.apache.parquet": {"schema": {"type": "string"}}},
        },
    },
)
def telemetry_parquet(service: ServiceDep, run_id: str = Path(max_length=64)) -> Response:
    folder = _run_folder(service, run_id)
    return Response(
        runfiles.parquet_bytes(folder),
        media_type="application/vnd.apache.parquet",
        headers=_attachment(f"{run_id}.parquet"),
    )


@files.get(
    "/runs/{run_id}/telemetry.npz",
    dependencies=[ReadDep],
    response_class=Response,
    responses={
        **responses(404, 422),
        200: {
            "description": "The run's 1 kHz telemetry for numpy.load: one array per column, the"
            " mode as its code and `mode_labels` their names",
            "content": {"application/octet-stream": {"schema": {"type": "string"}}},
        },
    },
)
def telemetry_npz(service: ServiceDep, run_id: str = Path(max_length=64)) -> Response:
    folder = _run_folder(service, run_id)
    return Response(
        runfiles.npz_bytes(folder),
        media_type="application/octet-stream",
        headers=_attachment(f"{run_id}.npz"),
    )
