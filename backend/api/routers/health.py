from __future__ import annotations

from fastapi import APIRouter, Request

from backend.api.deps import ReadDep
from backend.api.errors import responses
from backend.api.schemas import Scene, Status

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Status, responses=responses())
def health() -> dict[str, str]:
    """{"status": "ok"} while the server answers (open to all, for health checks)."""
    return {"status": "ok"}


@router.get("/scene", dependencies=[ReadDep], response_model=Scene, responses=responses())
def scene(request: Request) -> dict[str, int | None]:
    """The loopback port of the viser 3D scene (None when it is off)."""
    s = request.app.state.scene
    return {"viser_port": s.port if s is not None else None}
