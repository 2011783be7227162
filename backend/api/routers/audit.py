"""The audit log: every command, who sent it, when, and what came of it."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query

from backend.api.deps import ReadDep, ServiceDep
from backend.api.errors import responses
from backend.api.schemas import AuditEntry
from backend.runtime.store.queries import MAX_PAGE, AuditQuery

router = APIRouter(tags=["audit"])


@router.get(
    "/audit", dependencies=[ReadDep], response_model=list[AuditEntry], responses=responses(422)
)
def audit(
    service: ServiceDep,
    client: str | None = Query(None, max_length=64, description="only this client's"),
    command: str | None = Query(None, max_length=64, description="only this command (e.g. stop)"),
    since: float | None = Query(None, ge=0.0, le=1e11, description="at or after, s since epoch"),
    until: float | None = Query(None, ge=0.0, le=1e11, description="before, s since the epoch"),
    limit: int = Query(100, ge=1, le=MAX_PAGE, description="at most this many"),
    offset: int = Query(0, ge=0, le=10**9, description="skip this many (paging)"),
    newest_first: bool = Query(False, description="newest first (the last entries)"),
) -> list[dict[str, Any]]:
    """Entries of the audit log, oldest first (or newest first), from its index (which takes
    in new entries a few times a second). Each has the time, the client's name, the command,
    its result, and the command's details (axis, target, changes, ...)."""
    return service.audit_entries(
        AuditQuery(client, command, since, until, limit, offset, newest_first)
    )
