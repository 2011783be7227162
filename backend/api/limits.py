"""Bounded inputs, before any parsing that could cost memory: an ASGI middleware.

- headers over MAX_HEADER_BYTES in all: 431;
- a body over MAX_BODY_BYTES (by Content-Length, or counted as it streams): 413, and the rest is
  never read;
- a JSON body nested deeper than MAX_DEPTH: 400.
Stop and E-STOP are exempt from all of it: nothing but the token may stand before them, so their
headers and body are not even looked at. OPTIONS on a route answers 204 with the methods it
takes (`Allow`), and a method a route does not take gets 405 with the same, complete list.
"""

from __future__ import annotations

import json
import re
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from starlette.routing import compile_path

from backend.api.wsinput import MAX_DEPTH, depth_exceeds

MAX_BODY_BYTES = 64 * 1024
MAX_HEADER_BYTES = 8 * 1024
EXEMPT = re.compile(r"/(e?stop)$")

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


async def _answer(send: Send, status: int, detail: str, headers: list[tuple[bytes, bytes]]) -> None:
    body = json.dumps({"detail": detail}).encode() if status != 204 else b""
    head = [(b"content-type", b"application/json")] if body else []
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [*head, (b"content-length", str(len(body)).encode()), *headers],
        }
    )
    await send({"type": "http.response.body", "body": body})


class InputLimits:
    def __init__(self, app: ASGIApp, routes: list[tuple[str, set[str]]]) -> None:
        """routes: (path template, methods) of every HTTP route, as mounted."""
        self.app = app
        self._routes = [(compile_path(path)[0], methods) for path, methods in routes]

    def allowed(self, path: str) -> list[str] | None:
        """The methods of the routes at this path (None: no route there)."""
        methods: set[str] = set()
        for regex, route_methods in self._routes:
            if regex.match(path):
                methods |= route_methods
        if not methods:
            return None
        return sorted(methods | {"OPTIONS"})

    async def __call__(  # noqa: PLR0911 - one early answer per limit
        self, scope: Scope, receive: Receive, send: Send
    ) -> None:
        if scope["type"] != "http" or EXEMPT.search(scope["path"]):
            await self.app(scope, receive, send)
            return
        if sum(len(k) + len(v) for k, v in scope["headers"]) > MAX_HEADER_BYTES:
            await _answer(send, 431, f"request headers over {MAX_HEADER_BYTES} bytes", [])
            return
        method = scope["method"]
        allowed = self.allowed(scope["path"])
        if allowed is not None and (method == "OPTIONS" or method not in allowed):
            allow = [(b"allow", ", ".join(allowed).encode())]
            if method == "OPTIONS":
                await _answer(send, 204, "", allow)
            else:
                await _answer(send, 405, f"{method} is not one of {', '.join(allowed)}", allow)
            return
        headers = dict(scope["headers"])
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            await _answer(send, 413, f"request body over {MAX_BODY_BYTES} bytes (64 KiB)", [])
            return
        body = bytearray()
        more = True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                await self.app(scope, _replay(message, receive), send)
                return
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > MAX_BODY_BYTES:
                await _answer(send, 413, f"request body over {MAX_BODY_BYTES} bytes (64 KiB)", [])
                return
        content_type = headers.get(b"content-type", b"")
        if body and b"json" in content_type and depth_exceeds(bytes(body)):
            await _answer(send, 400, f"JSON body nested deeper than {MAX_DEPTH} levels", [])
            return
        whole = {"type": "http.request", "body": bytes(body), "more_body": False}
        await self.app(scope, _replay(whole, receive), send)


def _replay(first: Message, receive: Receive) -> Receive:
    """A receive that gives the message read already (the whole body), then waits on the
    connection as before: a response that listens for a disconnect (a streamed file) must
    not hear one that did not happen."""
    given = False

    async def replay() -> Message:
        nonlocal given
        if not given:
            given = True
            return first
        return await receive()

    return replay
