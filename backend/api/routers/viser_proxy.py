"""The viser scene through the API's own port: one address serves the whole console.

viser listens on loopback only. Its client is one HTML page that opens its WebSocket at the
page's own URL, so serving the page at /viser/ makes it connect to /viser, which is bridged here
to viser's socket (with viser's versioned subprotocol). The scene only displays: the console adds
no controls to it.
"""

from __future__ import annotations

import asyncio
import contextlib

import httpx
import websockets
from fastapi import APIRouter, HTTPException, Request, WebSocket, status
from fastapi.responses import Response
from starlette.websockets import WebSocketDisconnect

router = APIRouter(include_in_schema=False)


def _port(app: object) -> int:
    scene = getattr(app.state, "scene", None)  # type: ignore[attr-defined]
    if scene is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "the 3D scene is off (--no-viser)")
    return int(scene.port)


@router.get("/viser/")
async def page(request: Request) -> Response:
    cache = request.app.state.__dict__.setdefault("viser_page", {})
    if "body" not in cache:
        port = _port(request.app)
        async with httpx.AsyncClient(timeout=10.0) as client:
            upstream = await client.get(f"http://127.0.0.1:{port}/")
        if upstream.status_code != 200:
            raise HTTPException(status.HTTP_502_BAD_GATEWAY, "the 3D scene did not answer")
        cache["body"] = upstream.content
        cache["type"] = upstream.headers.get("content-type", "text/html")
    return Response(cache["body"], media_type=cache["type"])


@router.websocket("/viser")
async def bridge(websocket: WebSocket) -> None:
    try:
        port = _port(websocket.app)
    except HTTPException:
        await websocket.close(code=4404, reason="the 3D scene is off")
        return
    protocols = list(websocket.scope.get("subprotocols", []))
    async with websockets.connect(
        f"ws://127.0.0.1:{port}", subprotocols=protocols or None, max_size=None, open_timeout=5
    ) as upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)

        async def to_browser() -> None:
            async for message in upstream:
                if isinstance(message, bytes):
                    await websocket.send_bytes(message)
                else:
                    await websocket.send_text(message)

        async def to_viser() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                await upstream.send(data if data is not None else message.get("text", ""))

        tasks = [asyncio.create_task(to_browser()), asyncio.create_task(to_viser())]
        _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(
                asyncio.CancelledError,
                WebSocketDisconnect,
                websockets.ConnectionClosed,
                RuntimeError,
            ):
                await task
