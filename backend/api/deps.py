"""Dependencies: the service, who is calling (a display name and the lease token they carry),
and the bearer-token rule.

Nothing here refuses a request for the form of a name: a client id that is too long or not
printable is cut down and kept (and the audit log says so), so that no header can stand
between a client and Stop or E-STOP. Only the bearer token, when one is configured, gates a
request; reads too, unless the console was started with --public-read.
"""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import Depends, Header, HTTPException, Path, Request, Response, WebSocket, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from backend.runtime.lease import Caller
from backend.runtime.service import ConsoleService

CLIENT_ID_MAX = 64
LEASE_HEADER = "X-Lease-Token"

bearer = HTTPBearer(
    auto_error=False,
    description="The console's token (--token or PIEZO_CONSOLE_TOKEN), when one is set",
)


def get_service(request: Request) -> ConsoleService:
    service: ConsoleService = request.app.state.console
    return service


ServiceDep = Annotated[ConsoleService, Depends(get_service)]
AXIS_PATTERN = r"^[a-z][a-z0-9_]{0,15}$"


def axis_path(
    axis: Annotated[
        str,
        Path(
            pattern=AXIS_PATTERN,
            max_length=16,
            description="an axis's name, as GET /api/v1/axes lists them (404 if none)",
        ),
    ],
) -> None:
    """The {axis} of /api/v1/axes/{axis}/...: its form, checked and documented."""


def selected_axis(request: Request) -> str | None:
    """The axis a route acts on: the path's {axis} under /api/v1/axes/, else None (the routes
    of a one-axis console: the first axis, or every axis for Stop and Reset)."""
    name = request.path_params.get("axis")
    if name is None:
        return None
    service: ConsoleService = request.app.state.console
    if name not in service.axes:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"no axis {name!r} (axes: {', '.join(service.axes)})"
        )
    return str(name)


AxisDep = Annotated[str | None, Depends(selected_axis)]


def client_name(raw: str | None, peer: str) -> tuple[str, bool]:
    """A printable name of at most CLIENT_ID_MAX characters, and whether the given one was
    malformed (then cut down, never refused)."""
    if not raw:
        return f"anonymous@{peer}", False
    clean = "".join(ch for ch in raw if ch.isprintable())[:CLIENT_ID_MAX]
    return (clean or f"anonymous@{peer}"), clean != raw


def caller(
    request: Request,
    response: Response,
    x_client_id: Annotated[
        str | None,
        Header(
            alias="X-Client-Id",
            description="A display name for the audit log and the lease, not a credential: "
            "any text, cut to 64 printable characters",
        ),
    ] = None,
    lease_token: Annotated[
        str | None,
        Header(
            alias=LEASE_HEADER,
            description="The control lease's token: from POST /lease, or from this header "
            "in the answer to the first command while nobody held control",
        ),
    ] = None,
) -> Caller:
    """Who is calling. A lease granted during the request comes back in the X-Lease-Token
    response header."""
    peer = request.client.host if request.client else "unknown"
    name, malformed = client_name(x_client_id, peer)
    if malformed:
        request.app.state.console.audit.record(
            name, "client id", "cut down", malformed=True, length=len(x_client_id or "")
        )

    def grant(token: str) -> None:
        response.headers[LEASE_HEADER] = token
        request.state.granted_lease = token  # for an answer the route did not make (LeaseHeader)

    return Caller(name, lease_token or None, grant)


CallerDep = Annotated[Caller, Depends(caller)]


class LeaseHeader:
    """ASGI middleware: a lease granted during a request that then failed (a reset the stage
    refused, a move to a latched stage) still reaches its caller in the X-Lease-Token header
    of the error answer; else the lease would be held by a client that never learned it."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_lease(message: Any) -> None:
            if message["type"] == "http.response.start":
                token = scope.get("state", {}).get("granted_lease")
                name = LEASE_HEADER.lower().encode()
                headers = list(message.get("headers", []))
                if token and all(k.lower() != name for k, _ in headers):
                    message = {**message, "headers": [*headers, (name, token.encode())]}
            await send(message)

        await self.app(scope, receive, send_with_lease)


def _check(request: Request, credentials: HTTPAuthorizationCredentials | None) -> None:
    token: str | None = request.app.state.token
    if token is None:
        return
    given = credentials.credentials if credentials is not None else ""
    if not hmac.compare_digest(given.encode(), token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing or wrong bearer token",
            headers={"WWW-Authenticate": "Bearer"},
        )


def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)] = None,
) -> None:
    """With a token configured, state-changing requests need 'Authorization: Bearer <token>'."""
    _check(request, credentials)


def require_read_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)] = None,
) -> None:
    """Reads need the token too, unless the console serves them openly (--public-read)."""
    if not request.app.state.public_read:
        _check(request, credentials)


def may_read(request: Request) -> bool:
    """Whether this request may read (require_read_token without the 401), for answers open to
    all that say more to a reader. The header is read here, not declared: a route open to all
    must not announce a security scheme it does not enforce."""
    if request.app.state.public_read or request.app.state.token is None:
        return True
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    token: str = request.app.state.token
    return scheme.lower() == "bearer" and hmac.compare_digest(given.encode(), token.encode())


AuthDep = Depends(require_token)
ReadDep = Depends(require_read_token)


def ws_token_ok(websocket: WebSocket) -> bool:
    """The token rule for WebSockets: 'Authorization: Bearer <token>', or ?token=... (browsers
    set no headers on a WebSocket)."""
    token: str | None = websocket.app.state.token
    if token is None:
        return True
    scheme, _, given = websocket.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer":
        given = websocket.query_params.get("token", "")
    return hmac.compare_digest(given.encode(), token.encode())
