from __future__ import annotations

from fastapi import APIRouter, Request

router = APIRouter(tags=["health"])


@router.get("/health")
def health() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/scene")
def scene(request: Request) -> dict[str, int | None]:
    """The loopback port of the viser 3D scene (None when it is off)."""
    s = request.app.state.scene
    return {"viser_port": s.port if s is not None else None}
