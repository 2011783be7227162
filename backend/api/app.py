"""The app factory, around a console service the CLI has started (stage, control loops,
recorder, audit log): the lifespan starts the telemetry hub (and the 3D scene), hangs them on
app.state, and at the end closes the service with the drives at zero. One uvicorn worker only: a
second would start a second control loop on the same stage."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from backend.api.deps import LeaseHeader, axis_path
from backend.api.errors import responses
from backend.api.hub import TelemetryHub
from backend.api.limits import InputLimits
from backend.api.routers import (
    audit,
    axes,
    commission,
    config,
    health,
    jog,
    lease,
    motion,
    moves,
    runs,
    sim,
    state,
    viser_proxy,
)
from backend.api.routers import telemetry as telemetry_router
from backend.api.schemas import DISTANCES, POSITIONS
from backend.runtime.service import ConsoleService, InvalidInput, NoAnswer, Refused

PREFIX = "/api/v1"
AXIS_PREFIX = PREFIX + "/axes/{axis}"
# The page: inside the package where a wheel put it (setup.py), else frontend/ of the checkout
# of an editable install.
PACKAGED_PAGE = Path(__file__).resolve().parents[1] / "web"
CHECKOUT_PAGE = Path(__file__).resolve().parents[2] / "frontend"
FRONTEND_DIR = PACKAGED_PAGE if PACKAGED_PAGE.is_dir() else CHECKOUT_PAGE


@dataclass(frozen=True, slots=True)
class Settings:
    token: str | None = None
    public_read: bool = False  # with a token: reads open to anyone (--public-read)
    viser: bool = True  # the 3D scene, on loopback; off for headless test servers
    frontend_dir: Path = FRONTEND_DIR


def _plain_errors(raw: Sequence[Any]) -> list[dict[str, Any]]:
    """Validation errors as a user reads them. A field that may be left out is "a number or
    nothing" to the validator, which reports a bad number against both: "should be a finite
    number" at loc (..., "target_um", "float") and "should be None" at (..., "none"). The
    second says nothing to someone who sent a number, so it goes, and the first is reported at
    the field itself."""
    errors = [
        {
            "loc": list(e.get("loc", ())),
            "msg": e.get("msg", ""),
            "type": e.get("type", "value_error"),
        }
        for e in raw
    ]
    branches = {
        tuple(e["loc"][:-1])
        for e in errors
        if e["type"] == "none_required" and e["loc"] and e["loc"][-1] == "none"
    }
    plain = []
    for e in errors:
        parent = tuple(e["loc"][:-1])
        if parent in branches:
            if e["type"] == "none_required":
                continue
            e["loc"] = list(parent)
        plain.append(e)
    return plain


def create_app(settings: Settings, service: ConsoleService) -> FastAPI:
    """The app around a started console service; the app's end closes it (drives to zero)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        hub = TelemetryHub({name: axis.ring for name, axis in service.axes.items()})
        app.state.console = service
        app.state.hub = hub
        hub.start(asyncio.get_running_loop())
        scene = None
        if settings.viser:
            from backend.viz.scene import StageScene

            scene = StageScene(list(service.axes.values()))
            scene.start()
        app.state.scene = scene
        try:
            yield
        finally:
            if scene is not None:
                scene.close()
            hub.close()
            service.close()

    app = FastAPI(
        title="piezo-vcm-console",
        version="0.1.0",
        lifespan=lifespan,
        description=DESCRIPTION,
        docs_url=None,  # served by _mount_docs from an installed package, not a CDN
        redoc_url=None,
    )
    app.state.token = settings.token
    app.state.public_read = settings.public_read or settings.token is None
    app.openapi = lambda: _openapi(app, service, settings.token is not None)  # type: ignore[method-assign]

    @app.exception_handler(InvalidInput)
    async def invalid(_: Request, exc: InvalidInput) -> JSONResponse:
        return JSONResponse(
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
            content={
                "detail": [{"loc": ["body", exc.field], "msg": str(exc), "type": "value_error"}]
            },
        )

    @app.exception_handler(RequestValidationError)
    async def validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        # The echoed input may be NaN or infinity, which JSON cannot carry: name it in words.
        errors = _plain_errors(exc.errors())
        return JSONResponse(
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, content={"detail": errors}
        )

    @app.exception_handler(Refused)
    async def refused(_: Request, exc: Refused) -> JSONResponse:
        return JSONResponse(status_code=status.HTTP_409_CONFLICT, content={"detail": str(exc)})

    @app.exception_handler(NoAnswer)
    async def no_answer(_: Request, exc: NoAnswer) -> JSONResponse:
        return JSONResponse(
            status_code=status.HTTP_503_SERVICE_UNAVAILABLE, content={"detail": str(exc)}
        )

    # Everything an axis has, under /api/v1/axes/{axis}/, and at /api/v1/ for the first axis
    # (Stop and Reset: every axis), so that one-axis scripts keep working.
    per_axis = (
        state.router,
        moves.router,
        jog.router,
        motion.router,
        config.router,
        runs.router,
        sim.router,
        commission.router,
    )
    console = (
        health.router,
        axes.router,
        moves.coordinated,
        motion.estop_router,
        runs.files,
        audit.router,
        lease.router,
        telemetry_router.router,
    )
    mounted: list[tuple[str, Any]] = []
    for router in (*console, *per_axis):
        app.include_router(router, prefix=PREFIX)
        mounted.append((PREFIX, router))
    for router in per_axis:
        app.include_router(
            router,
            prefix=AXIS_PREFIX,
            dependencies=[Depends(axis_path)],
            responses=responses(404),
        )
        mounted.append((AXIS_PREFIX, router))
    app.include_router(viser_proxy.router)
    _mount_docs(app)
    _mount_frontend(app, settings.frontend_dir)
    methods = [
        (prefix + route.path, set(route.methods))
        for prefix, router in mounted
        for route in router.routes
        if getattr(route, "methods", None)
    ]
    app.add_middleware(LeaseHeader)
    app.add_middleware(InputLimits, routes=methods)
    return app


DESCRIPTION = """Operator console for the combined piezo-VCM nanopositioning stage.

Positions are in um, errors in nm, times in s, voltages in V. Commands need the control lease:
the first command while nobody holds it takes it, and its answer carries the lease token in
the `X-Lease-Token` header; send it with every command after (or take the lease with
`POST /lease`). Stop and E-STOP need no lease and are never refused for their headers or body.
With a token configured, every request but `/health` needs `Authorization: Bearer <token>`
(reads too, unless the console was started with `--public-read`). Inputs are bounded: bodies
to 64 KiB (413), headers to 8 KiB (431), JSON to 32 levels (400)."""


def _openapi(app: FastAPI, service: ConsoleService, secured: bool) -> dict[str, Any]:
    """The document as this console runs: the token's scheme only when there is a token, and
    the sensor's own range as the bounds of positions."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes
    )
    if not secured:
        schema.get("components", {}).pop("securitySchemes", None)
        for item in schema.get("paths", {}).values():
            for operation in item.values():
                if isinstance(operation, dict):
                    operation.pop("security", None)
    _axis_operations(schema, list(service.axes))
    # Any axis's sensor range bounds a position (each axis checks its own, naming it).
    lo = round(min(a.sensor_min_m for a in service.axes.values()) * 1e6, 6)
    hi = round(max(a.sensor_max_m for a in service.axes.values()) * 1e6, 6)
    models = schema.get("components", {}).get("schemas", {})
    targets = models.get("CoordinatedMoveRequest", {}).get("properties", {}).get("targets_um", {})
    for value in targets.get("patternProperties", {}).values():
        if value.get("type") == "number":
            value["minimum"], value["maximum"] = lo, hi
    for bounds, groups in (((lo, hi), POSITIONS), ((lo - hi, hi - lo), DISTANCES)):
        for model, fields in groups.items():
            for name in fields:
                prop = models.get(model, {}).get("properties", {}).get(name, {})
                for option in prop.get("anyOf", [prop]):
                    if option.get("type") == "number":
                        option["minimum"], option["maximum"] = bounds
    app.openapi_schema = schema
    return schema


def _axis_operations(schema: dict[str, Any], axes: list[str]) -> None:
    """The routes of one axis are mounted twice (for the first axis, and under
    /api/v1/axes/{axis}/): a named operation gets its own name under the axis, its links
    carry the axis along, and {axis} is one of this console's axes."""
    paths = schema.get("paths", {})
    for path, item in paths.items():
        if not path.startswith(AXIS_PREFIX):
            continue
        for operation in item.values():
            if not isinstance(operation, dict):
                continue
            for parameter in operation.get("parameters", []):
                if parameter.get("in") == "path" and parameter.get("name") == "axis":
                    parameter["schema"] = {**parameter.get("schema", {}), "enum": axes}
            if operation.get("operationId") in ("get_move",):
                operation["operationId"] += "_on_axis"
            for response in operation.get("responses", {}).values():
                links = response.get("links")
                if links:  # new objects: the route's own are shared by both mounts
                    response["links"] = {
                        name: {
                            "operationId": "get_move_on_axis",
                            "parameters": {**link["parameters"], "axis": "$request.path.axis"},
                        }
                        if link.get("operationId") == "get_move"
                        else link
                        for name, link in links.items()
                    }


def _page_missing(frontend: Path) -> str | None:
    """What keeps the page from being served, in words that say how to mend it; None if whole."""
    needed = [
        frontend / "index.html",
        frontend / "src" / "console.js",
        frontend / "src" / "console.css",
        frontend / "src" / "format.js",
        frontend / "src" / "plots.js",
        frontend / "node_modules" / "uplot" / "dist" / "uPlot.iife.min.js",
        frontend / "node_modules" / "uplot" / "dist" / "uPlot.min.css",
    ]
    absent = [str(p) for p in needed if not p.is_file()]
    if not absent:
        return None
    if frontend == CHECKOUT_PAGE:
        mend = "in the checkout, scripts/setup.sh fetches uPlot into frontend/node_modules"
    else:
        mend = "reinstall the package from a wheel built with its page (pip wheel .)"
    return f"the browser console is not installed: missing {', '.join(absent)}; {mend}"


def _mount_docs(app: FastAPI) -> None:
    """/docs (Swagger UI) and /redoc with their scripts and styles from the fastapi-offline
    package (installed from PyPI), so that they work on a lab network with no internet."""
    import fastapi_offline  # the assets only; its FastAPI subclass is not used

    assets = Path(fastapi_offline.__file__).parent / "static"
    app.mount("/docs-assets", StaticFiles(directory=assets), name="docs-assets")
    title = f"{app.title}: API"
    # The pages may not reach out either (ReDoc's footer logo is on a CDN): images and requests
    # from this console only.
    offline = {"Content-Security-Policy": "img-src 'self' data: blob:; connect-src 'self'"}

    @app.get("/docs", include_in_schema=False)
    def swagger() -> HTMLResponse:
        page = get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=title,
            swagger_js_url="/docs-assets/swagger-ui-bundle.js",
            swagger_css_url="/docs-assets/swagger-ui.css",
            swagger_favicon_url="/docs-assets/favicon.png",
        )
        page.headers.update(offline)
        return page

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        page = get_redoc_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=title,
            redoc_js_url="/docs-assets/redoc.standalone.js",
            redoc_favicon_url="/docs-assets/favicon.png",
            with_google_fonts=False,
        )
        page.headers.update(offline)
        return page


def _mount_frontend(app: FastAPI, frontend: Path) -> None:
    """The browser console at /, its script and styles, and uPlot from node_modules (installed
    by scripts/setup.sh from the npm registry; never committed)."""
    index = frontend / "index.html"
    uplot = frontend / "node_modules" / "uplot" / "dist"

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        missing = _page_missing(frontend)
        if missing:
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, missing)
        return FileResponse(index, media_type="text/html")

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> Response:
        return Response(status_code=status.HTTP_204_NO_CONTENT)

    if (frontend / "src").is_dir():
        app.mount("/static", StaticFiles(directory=frontend / "src"), name="static")
    if uplot.is_dir():
        app.mount("/vendor/uplot", StaticFiles(directory=uplot), name="uplot")
