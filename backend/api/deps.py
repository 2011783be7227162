"""Dependencies: the service, the caller's identity, and the token rule for state changes."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Header, HTTPException, Request, status

from backend.runtime.service import ConsoleService


def get_service(request: Request) -> ConsoleService:
    service: ConsoleService = request.app.state.console
    return service


ServiceDep = Annotated[ConsoleService, Depends(get_service)]


def client_id(
    request: Request, x_client_id: Annotated[str | None, Header(max_length=64)] = None
) -> str:
    """Who is calling: the X-Client-Id header, else the peer address."""
    if x_client_id:
        return x_client_id
    host = request.client.host if request.client else "unknown"
    return f"anonymous@{host}"


ClientDep = Annotated[str, Depends(client_id)]


def require_token(request: Request, authorization: Annotated[str | None, Header()] = None) -> None:
    """With a token configured, state-changing requests need 'Authorization: Bearer <token>'."""
    token: str | None = request.app.state.token
    if token is None:
        return
    scheme, _, given = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.encode(), token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing or wrong bearer token",
            headers={"WWW-Authenticate": "Bearer"},
        )


AuthDep = Depends(require_token)
