from __future__ import annotations

from fastapi import APIRouter, Request

from backend.api.deps import ReadDep, ServiceDep, may_read
from backend.api.errors import responses
from backend.api.schemas import Health, ModeView, Scene
from backend.records import Mode

router = APIRouter(tags=["health"])


@router.get(
    "/health", response_model=Health, response_model_exclude_none=True, responses=responses()
)
def health(request: Request, service: ServiceDep) -> dict[str, str | float]:
    """{"status": "ok"} while the server answers (open to all, for health checks); to a caller
    who may read, also where the console keeps its data (`data_dir`) and the space its
    recorded telemetry takes (`telemetry_mb`)."""
    out: dict[str, str | float] = {"status": "ok"}
    if may_read(request):
        out["data_dir"] = str(service.data_dir)
        out["telemetry_mb"] = service.telemetry_mb()
    return out


@router.get("/modes", dependencies=[ReadDep], response_model=list[ModeView], responses=responses())
def modes() -> list[dict[str, str | int | bool]]:
    """Every mode an axis can be in, in telemetry's code order, with what it means: moving
    (the table driven), latched (drives at zero until a reset), tracking (a target of its own,
    so target less position is an error to show). Clients read their mode sets from here."""
    return [
        {
            "mode": m.value,
            "code": m.code,
            "moving": m.moving,
            "latched": m.latched,
            "tracking": m.tracking,
        }
        for m in Mode
    ]


@router.get("/scene", dependencies=[ReadDep], response_model=Scene, responses=responses())
def scene(request: Request) -> dict[str, int | None]:
    """The loopback port of the viser 3D scene (None when it is off)."""
    s = request.app.state.scene
    return {"viser_port": s.port if s is not None else None}
