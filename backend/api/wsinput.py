"""What a WebSocket may send the console, checked before anything is parsed that could cost:
text frames only (binary: close 1003), at most 64 KiB (larger: the server closes 1009), JSON
nested at most MAX_DEPTH deep and well formed (else close 1007), each with its reason."""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np
from fastapi import WebSocket, WebSocketDisconnect

MAX_FRAME_BYTES = 64 * 1024  # the server's ws_max_size
MAX_DEPTH = 32
UNSUPPORTED_DATA = 1003
INVALID_PAYLOAD = 1007
POLICY_VIOLATION = 1008


_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')
_STEP = np.zeros(256, np.int8)
_STEP[[ord("["), ord("{")]] = 1
_STEP[[ord("]"), ord("}")]] = -1


def depth_exceeds(text: str | bytes, limit: int = MAX_DEPTH) -> bool:
    """Whether JSON text nests arrays or objects deeper than limit (brackets in strings do not
    count): strings cut out by a regular expression and the nesting summed by numpy, before the
    recursive parser that would overflow, and in well under a millisecond for 64 KiB."""
    data = text.encode() if isinstance(text, str) else bytes(text)
    steps = _STEP[np.frombuffer(_STRING.sub(b"", data), np.uint8)]
    return steps.size > 0 and int(np.cumsum(steps, dtype=np.int32).max()) > limit


async def receive_json(websocket: WebSocket) -> Any:
    """The next JSON message, or None after closing the socket with the code and the reason
    for a frame that breaks the rules. WebSocketDisconnect when the peer went away."""
    message = await websocket.receive()
    if message["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(message.get("code", 1000))
    if message.get("bytes") is not None:
        await websocket.close(UNSUPPORTED_DATA, "binary frames are not accepted: send JSON text")
        return None
    text = message.get("text") or ""
    if depth_exceeds(text):
        await websocket.close(INVALID_PAYLOAD, f"JSON nested deeper than {MAX_DEPTH} levels")
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        await websocket.close(INVALID_PAYLOAD, f"not JSON: {exc.msg} at {exc.pos}"[:120])
        return None
