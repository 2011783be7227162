"""A Python client of the console's API (HTTP and WebSocket), for scripts and automation.

`ConsoleClient` is synchronous, `AsyncConsoleClient` the same for asyncio. Both speak to
`/api/v1` over httpx and to `/ws/telemetry` over websockets; neither imports the server, so a
script needs only this package and its three libraries (httpx, websockets, numpy).

Positions are in um, errors in nm, times in s, voltages in V, as in the API. A refused request
raises a `ConsoleError` subclass whose message is the server's own text:

    with ConsoleClient("http://127.0.0.1:8000") as console:
        metrics = console.move(target_um=250.0)         # waits until it settles
        print(metrics["settle_s"], metrics["final_error_nm"])

The control lease: the first command while nobody holds control takes it, and the server answers
with a lease token that this client keeps and sends with every later command (`X-Lease-Token`);
a command from anyone else gets `ConflictError` naming the holder, until the lease is released
(closing the client does), taken over (`acquire(takeover=True)`, audited) or idle for five
minutes. `client_id` is the name the page and the audit log show, not a credential. Anyone may
stop and e-stop.

Every call of the API is written once, in `_Calls` (client/calls.py), as a generator of the
requests and pauses it needs; the synchronous and the asyncio client here differ only in how
they carry those out. The errors are in client/errors.py.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Iterator
from types import TracebackType
from typing import Any, Self

import httpx
import websockets
import websockets.sync.client

from backend.client.calls import (
    API_PREFIX,
    DEFAULT_CLIENT_ID,
    LEASE_HEADER,
    Steps,
    T,
    _Calls,
    _Pause,
    _Request,
    _samples,
    _telemetry_path,
    parse_telemetry_csv,
)
from backend.client.errors import (
    AuthError,
    ConflictError,
    ConsoleError,
    MoveFailed,
    MoveTimeout,
    NotFoundError,
    ValidationError,
    raise_for_response,
)

__all__ = [
    "API_PREFIX",
    "DEFAULT_CLIENT_ID",
    "LEASE_HEADER",
    "AsyncConsoleClient",
    "AuthError",
    "ConflictError",
    "ConsoleClient",
    "ConsoleError",
    "MoveFailed",
    "MoveTimeout",
    "NotFoundError",
    "ValidationError",
    "parse_telemetry_csv",
    "raise_for_response",
]


# --- the synchronous client -------------------------------------------------------------------
class ConsoleClient(_Calls):
    """A synchronous client of one console.

    base_url: the console's address, e.g. "http://127.0.0.1:8000" (with or without /api/v1).
    token: the bearer token, if the server was started with one.
    client_id: the name the page and the audit log show for this client.
    timeout_s: the HTTP timeout of each request, s.
    release_on_close: close() (and leaving a `with` block) gives back the control lease if
        this client holds it, so that the next script or the page can take control.
    """

    _http: httpx.Client
    _http_class = httpx.Client

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Give back the control lease if this client holds it, and close the connection
        (an axis view closes nothing: its client does)."""
        if self._view:
            return
        if self.release_on_close:
            self._carry_out(self._give_back())
        self._http.close()

    def _carry_out(self, steps: Steps[T]) -> T:
        answer: Any = None
        failure: ConsoleError | None = None
        while True:
            try:
                step = steps.send(answer) if failure is None else steps.throw(failure)
            except StopIteration as done:
                return done.value
            answer = failure = None
            if isinstance(step, _Pause):
                time.sleep(step.seconds)
                continue
            try:
                answer = self._send(step)
            except httpx.TransportError as exc:
                failure = self._session.unreachable(exc)
            except ConsoleError as exc:
                failure = exc

    def _send(self, step: _Request) -> Any:
        session = self._session
        if session.gated(step):
            with session.sync_gate:
                response = self._http.request(step.method, step.path, **session.request_args(step))
                return session.answer(step, response)
        response = self._http.request(step.method, step.path, **session.request_args(step))
        return session.answer(step, response)

    def telemetry(
        self, open_timeout_s: float = 10.0, axes: list[str] | None = None
    ) -> Iterator[dict[str, Any]]:
        """Live samples from /ws/telemetry, one dict each (axis, seq, t_s, position_um,
        target_um, vcm_voltage_v, pzt_voltage_v, coil_current_a, mode, ...), about 1000 a
        second per axis (the axes given; an axis view: its own; else every axis), until
        you stop iterating. Each message is acknowledged once you have taken its samples: read
        slower than they come and you get the newest samples, never stale ones (seq jumps
        where some were left out). The socket closes when the loop ends or the iterator is
        closed."""
        url = self._session.ws_url(_telemetry_path(axes or self._own_axes()))
        with websockets.sync.client.connect(
            url, open_timeout=open_timeout_s, additional_headers=self._session.ws_headers()
        ) as ws:
            for message in ws:
                samples, ack = _samples(message)
                yield from samples
                if ack is not None:
                    ws.send(ack)


# --- the asyncio client -----------------------------------------------------------------------
class AsyncConsoleClient(_Calls):
    """The asyncio twin of ConsoleClient: the same calls, awaited."""

    _http: httpx.AsyncClient
    _http_class = httpx.AsyncClient

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Give back the control lease if this client holds it, and close the connection
        (an axis view closes nothing: its client does)."""
        if self._view:
            return
        if self.release_on_close:
            await self._carry_out(self._give_back())
        await self._http.aclose()

    async def _carry_out(self, steps: Steps[T]) -> T:
        answer: Any = None
        failure: ConsoleError | None = None
        while True:
            try:
                step = steps.send(answer) if failure is None else steps.throw(failure)
            except StopIteration as done:
                return done.value
            answer = failure = None
            if isinstance(step, _Pause):
                await asyncio.sleep(step.seconds)
                continue
            try:
                answer = await self._send(step)
            except httpx.TransportError as exc:
                failure = self._session.unreachable(exc)
            except ConsoleError as exc:
                failure = exc

    async def _send(self, step: _Request) -> Any:
        session = self._session
        http = self._http
        if session.gated(step):
            async with session.async_gate:
                response = await http.request(step.method, step.path, **session.request_args(step))
                return session.answer(step, response)
        response = await http.request(step.method, step.path, **session.request_args(step))
        return session.answer(step, response)

    async def telemetry(
        self, open_timeout_s: float = 10.0, axes: list[str] | None = None
    ) -> AsyncIterator[dict[str, Any]]:
        """Live samples from /ws/telemetry (see ConsoleClient.telemetry)."""
        url = self._session.ws_url(_telemetry_path(axes or self._own_axes()))
        async with websockets.connect(
            url, open_timeout=open_timeout_s, additional_headers=self._session.ws_headers()
        ) as ws:
            async for message in ws:
                samples, ack = _samples(message)
                for sample in samples:
                    yield sample
                if ack is not None:
                    await ws.send(ack)
