"""A Python client of the console's API (HTTP and WebSocket), for scripts and automation.

`ConsoleClient` is synchronous, `AsyncConsoleClient` the same for asyncio. Both speak to
`/api/v1` over httpx and to `/ws/telemetry` over websockets; neither imports the server, so a
script needs only this module and its three libraries (httpx, websockets, numpy).

Positions are in um, errors in nm, times in s, voltages in V, as in the API. A refused request
raises a `ConsoleError` subclass whose message is the server's own text:

    with ConsoleClient("http://127.0.0.1:8000") as console:
        metrics = console.move(target_um=250.0)         # waits until it settles
        print(metrics["settle_s"], metrics["final_error_nm"])

The control lease belongs to a client id (the X-Client-Id header, "python-client" unless you
give one): the first command takes it, and a command from anyone else gets `ConflictError`
until it is released (closing the client does), taken over (`acquire(takeover=True)`) or idle
for five minutes. Stop and e-stop need no lease.
"""

from __future__ import annotations

import asyncio
import csv
import io
import json
import time
from collections.abc import AsyncIterator, Iterator
from types import TracebackType
from typing import Any, Self

import httpx
import numpy as np
import websockets
import websockets.sync.client

API_PREFIX = "/api/v1"
DEFAULT_CLIENT_ID = "python-client"
POLL_S = 0.02
# Move statuses the server reports; only "settled" is success.
RUNNING = ("queued", "moving")
INTEGER_COLUMNS = ("seq",)
TEXT_COLUMNS = ("mode",)


# --- errors -----------------------------------------------------------------------------------
class ConsoleError(Exception):
    """Anything the console refused or could not do; `status_code` is the HTTP status (None
    when the server was not reached) and the message is the server's text."""

    def __init__(self, message: str, status_code: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.status_code = status_code


class ValidationError(ConsoleError):
    """422: invalid input (NaN, out of the soft limits, wrong type, unknown field). The stage
    did nothing. `field` names the first offending field, `errors` lists them all."""

    def __init__(self, message: str, field: str | None, errors: list[dict[str, Any]]) -> None:
        super().__init__(message, 422)
        self.field = field
        self.errors = errors


class ConflictError(ConsoleError):
    """409: refused by state (fault, e-stop, another client holds the control lease)."""


class AuthError(ConsoleError):
    """401: missing or wrong bearer token for a state-changing request."""


class NotFoundError(ConsoleError):
    """404: no such move or run (or fault injection asked of a real stage)."""


class MoveFailed(ConsoleError):  # noqa: N818 - the name the interface gives it
    """The move ended without settling: stopped, superseded by another command, or failed
    (fault, e-stop, timeout on the server). `record` is the server's move record."""

    def __init__(self, record: dict[str, Any]) -> None:
        reason = record.get("reason") or "no reason given"
        super().__init__(
            f"move {record.get('move_id')} to {record.get('target_um')} um "
            f"{record.get('status')}: {reason}"
        )
        self.record = record
        self.move_id: str = str(record.get("move_id"))


class MoveTimeout(ConsoleError):  # noqa: N818 - the name the interface gives it
    """The move had not finished within the client's timeout_s. The stage may still be moving:
    call stop() if that matters. `record` is the last move record seen."""

    def __init__(self, record: dict[str, Any], timeout_s: float) -> None:
        super().__init__(
            f"move {record.get('move_id')} to {record.get('target_um')} um not finished "
            f"within {timeout_s:g} s (status {record.get('status')})"
        )
        self.record = record
        self.move_id: str = str(record.get("move_id"))


def _field_of(loc: list[Any]) -> str | None:
    names = [str(part) for part in loc if isinstance(part, str) and part != "body"]
    return names[-1] if names else None


def raise_for_response(response: httpx.Response) -> None:
    """Raise the ConsoleError subclass for a failed response, with the server's message."""
    if response.is_success:
        return
    code = response.status_code
    try:
        detail: Any = response.json().get("detail", response.text)
    except (ValueError, AttributeError):
        detail = response.text
    if code == 422 and isinstance(detail, list):
        errors = [e for e in detail if isinstance(e, dict)]
        parts = []
        for e in errors:
            field = _field_of(list(e.get("loc", [])))
            msg = str(e.get("msg", ""))
            # The service's own messages already start with the field's name.
            parts.append(msg if field is None or msg.startswith(f"{field}:") else f"{field}: {msg}")
        first = _field_of(list(errors[0].get("loc", []))) if errors else None
        raise ValidationError("; ".join(parts) or response.text, first, errors)
    message = detail if isinstance(detail, str) else json.dumps(detail)
    if code == 422:
        raise ValidationError(message, None, [])
    kinds: dict[int, type[ConsoleError]] = {401: AuthError, 404: NotFoundError, 409: ConflictError}
    raise kinds.get(code, ConsoleError)(message, code)


# --- shared pieces ----------------------------------------------------------------------------
def _api_url(base_url: str) -> str:
    base = base_url.rstrip("/")
    return base if base.endswith(API_PREFIX) else base + API_PREFIX


def _ws_url(api_url: str, path: str) -> str:
    if api_url.startswith("https://"):
        return "wss://" + api_url.removeprefix("https://") + path
    return "ws://" + api_url.removeprefix("http://") + path


def _headers(token: str | None, client_id: str) -> dict[str, str]:
    headers = {"X-Client-Id": client_id}
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    return headers


def _body(body: dict[str, Any] | None) -> dict[str, Any]:
    """The request's JSON. NaN and infinity are sent as written (httpx would refuse them) so
    that the server, not the client, says why they are refused."""
    if body is None:
        return {}
    return {"content": json.dumps(body), "headers": {"Content-Type": "application/json"}}


def _move_body(target_um: float | None, by_um: float | None) -> dict[str, float]:
    if target_um is not None and by_um is None:
        return {"target_um": target_um}
    if by_um is not None and target_um is None:
        return {"by_um": by_um}
    raise ValueError("give exactly one of target_um and by_um")


def _finished(record: dict[str, Any]) -> bool:
    """A move is done when it left queued/moving and, if it settled, its metrics are in (the
    server computes them a fraction of a second after the move ends)."""
    if record.get("status") in RUNNING:
        return False
    return record.get("status") != "settled" or record.get("metrics") is not None


def _result(record: dict[str, Any]) -> dict[str, Any]:
    if record.get("status") != "settled":
        raise MoveFailed(record)
    metrics = dict(record["metrics"])
    metrics["move_id"] = record["move_id"]
    return metrics


def parse_telemetry_csv(text: str) -> dict[str, np.ndarray]:
    """A run's telemetry.csv as one numpy array per column: `seq` int64, `mode` str, the rest
    float64 (t_s in s, *_um in um, *_v in V, coil_current_a in A)."""
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        return {}
    rows = [row for row in reader if len(row) == len(header)]
    columns = list(zip(*rows, strict=True)) if rows else [() for _ in header]
    out: dict[str, np.ndarray] = {}
    for name, values in zip(header, columns, strict=True):
        if name in INTEGER_COLUMNS:
            out[name] = np.array(values, dtype=np.int64)
        elif name in TEXT_COLUMNS:
            out[name] = np.array(values, dtype=str)
        else:
            out[name] = np.array(values, dtype=np.float64)
    return out


def _samples(message: str | bytes) -> list[dict[str, Any]]:
    samples: list[dict[str, Any]] = json.loads(message).get("samples", [])
    return samples


# --- the synchronous client -------------------------------------------------------------------
class ConsoleClient:
    """A synchronous client of one console.

    base_url: the console's address, e.g. "http://127.0.0.1:8000" (with or without /api/v1).
    token: the bearer token, if the server was started with one.
    client_id: who this client is, for the control lease and the audit log.
    timeout_s: the HTTP timeout of each request, s.
    release_on_close: close() (and leaving a `with` block) gives back the control lease if
        this client holds it, so that the next script or the page can take control.
    """

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        client_id: str = DEFAULT_CLIENT_ID,
        timeout_s: float = 10.0,
        release_on_close: bool = True,
    ) -> None:
        self.api_url = _api_url(base_url)
        self.client_id = client_id
        self.release_on_close = release_on_close
        self._http = httpx.Client(
            base_url=self.api_url, headers=_headers(token, client_id), timeout=timeout_s
        )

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
        """Give back the control lease if this client holds it, and close the connection."""
        if self.release_on_close:
            try:
                if self.lease()["holder"] == self.client_id:
                    self.release()
            except ConsoleError:
                pass  # the server is gone or refused: nothing to give back
        self._http.close()

    def _request(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        try:
            response = self._http.request(method, path, **_body(body))
        except httpx.TransportError as exc:
            raise ConsoleError(f"cannot reach the console at {self.api_url}: {exc}") from exc
        raise_for_response(response)
        return response.json()

    # state and configuration
    def health(self) -> dict[str, str]:
        """{"status": "ok"} when the server answers."""
        result: dict[str, str] = self._request("GET", "/health")
        return result

    def state(self) -> dict[str, Any]:
        """The latest 1 kHz sample: mode, position_um, target_um, error_nm, in_position,
        vcm_voltage_v, pzt_voltage_v, coil_current_a, fault, time_s (stage time, s), ..."""
        result: dict[str, Any] = self._request("GET", "/state")
        return result

    def config(self) -> dict[str, Any]:
        """Soft limits (um), tolerance (nm), move timeout (s), following-error limit (um),
        controller, and the sensor's range (um)."""
        result: dict[str, Any] = self._request("GET", "/config")
        return result

    def set_config(self, **changes: float | str) -> dict[str, Any]:
        """PATCH /config with the given keys (soft_min_um, soft_max_um, tolerance_nm,
        move_timeout_s, following_error_um, controller); returns the new configuration."""
        result: dict[str, Any] = self._request("PATCH", "/config", dict(changes))
        return result

    # motion
    def move(
        self,
        target_um: float | None = None,
        by_um: float | None = None,
        wait: bool = True,
        timeout_s: float = 10.0,
    ) -> dict[str, Any]:
        """Move to target_um (absolute, um) or by by_um (relative to the current target, um).

        With wait (the default), polls the move until it ends and returns its metrics
        (spec/metrics.md: rough_s and settle_s in s, final_error_nm, overshoot_um, pulses,
        settled, ...) plus move_id; raises MoveFailed if it ended without settling and
        MoveTimeout after timeout_s. Without wait, returns {"move_id": ...} at once.
        """
        accepted = self._request("POST", "/move", _move_body(target_um, by_um))
        if not wait:
            return {"move_id": accepted["move_id"]}
        return self.wait_move(accepted["move_id"], timeout_s)

    def move_status(self, move_id: str) -> dict[str, Any]:
        """The move's record: status (queued, moving, settled, superseded, stopped, failed),
        target_um, start_um, reason, command_latency_ms, metrics (None until finished)."""
        result: dict[str, Any] = self._request("GET", f"/moves/{move_id}")
        return result

    def wait_move(self, move_id: str, timeout_s: float = 10.0) -> dict[str, Any]:
        """Wait for a move started without waiting; returns its metrics as move() does."""
        deadline = time.monotonic() + timeout_s
        while True:
            record = self.move_status(move_id)
            if _finished(record):
                return _result(record)
            if time.monotonic() > deadline:
                raise MoveTimeout(record, timeout_s)
            time.sleep(POLL_S)

    def jog(self, step_um: float, wait: bool = True, timeout_s: float = 10.0) -> dict[str, Any]:
        """A tweak: a relative move of step_um (um). Waits and returns metrics as move()."""
        accepted = self._request("POST", "/jog", {"step_um": step_um})
        if not wait:
            return {"move_id": accepted["move_id"]}
        return self.wait_move(accepted["move_id"], timeout_s)

    def jog_continuous(self, velocity_um_s: float) -> None:
        """Jog at velocity_um_s (um/s); it stops by itself unless renewed within 0.5 s."""
        self._request("POST", "/jog/continuous", {"velocity_um_s": velocity_um_s})

    def jog_stop(self) -> None:
        """End a continuous jog (the stage stops and holds)."""
        self._request("POST", "/jog/stop")

    def stop(self) -> None:
        """Halt and hold. Any client may stop the stage."""
        self._request("POST", "/stop")

    def estop(self) -> None:
        """Both drives to zero, latched until reset(). Any client may e-stop the stage."""
        self._request("POST", "/estop")

    def reset(self) -> None:
        """Clear a fault or an e-stop; the stage comes back idle."""
        self._request("POST", "/reset")

    # the control lease
    def lease(self) -> dict[str, Any]:
        """Who holds control: {"holder": client id or None, "since_s": s or None}."""
        result: dict[str, Any] = self._request("GET", "/lease")
        return result

    def acquire(self, takeover: bool = False) -> dict[str, Any]:
        """Take the control lease (from whoever holds it, with takeover; audited)."""
        result: dict[str, Any] = self._request("POST", "/lease/takeover" if takeover else "/lease")
        return result

    def release(self) -> dict[str, Any]:
        """Give the control lease back."""
        result: dict[str, Any] = self._request("DELETE", "/lease")
        return result

    # recorded runs and live telemetry
    def runs(self) -> list[dict[str, Any]]:
        """Every recorded motion, oldest first: run_id, started_wall, ended_wall (None while
        recording), samples, status ("complete" or "interrupted"), bytes."""
        result: list[dict[str, Any]] = self._request("GET", "/runs")
        return result

    def latest_run(self, timeout_s: float = 10.0) -> dict[str, Any] | None:
        """The newest run once its recording has ended (one second after the stage came to
        rest), or None if nothing was recorded yet. Call it before a move, so the move starts
        a run of its own, and after it, to get that run."""
        deadline = time.monotonic() + timeout_s
        while True:
            runs = self.runs()
            if not runs or runs[-1]["ended_wall"] is not None:
                return runs[-1] if runs else None
            if time.monotonic() > deadline:
                raise ConsoleError(f"run {runs[-1]['run_id']} still recording after {timeout_s} s")
            time.sleep(0.1)

    def run_telemetry(self, run_id: str) -> dict[str, np.ndarray]:
        """A recorded run's 1 kHz telemetry as numpy arrays, one per CSV column."""
        try:
            response = self._http.get(f"/runs/{run_id}/telemetry.csv")
        except httpx.TransportError as exc:
            raise ConsoleError(f"cannot reach the console at {self.api_url}: {exc}") from exc
        raise_for_response(response)
        return parse_telemetry_csv(response.text)

    def telemetry(self, open_timeout_s: float = 10.0) -> Iterator[dict[str, Any]]:
        """Live samples from /ws/telemetry, one dict each (seq, t_s, position_um, target_um,
        vcm_voltage_v, pzt_voltage_v, mode), about 1000 a second, until you stop iterating.
        The socket closes when the loop ends (break) or the iterator is closed."""
        url = _ws_url(self.api_url, "/ws/telemetry")
        with websockets.sync.client.connect(url, open_timeout=open_timeout_s) as ws:
            for message in ws:
                yield from _samples(message)


# --- the asyncio client -----------------------------------------------------------------------
class AsyncConsoleClient:
    """The asyncio twin of ConsoleClient: the same methods, awaited."""

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        client_id: str = DEFAULT_CLIENT_ID,
        timeout_s: float = 10.0,
        release_on_close: bool = True,
    ) -> None:
        self.api_url = _api_url(base_url)
        self.client_id = client_id
        self.release_on_close = release_on_close
        self._http = httpx.AsyncClient(
            base_url=self.api_url, headers=_headers(token, client_id), timeout=timeout_s
        )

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
        """Give back the control lease if this client holds it, and close the connection."""
        if self.release_on_close:
            try:
                if (await self.lease())["holder"] == self.client_id:
                    await self.release()
            except ConsoleError:
                pass
        await self._http.aclose()

    async def _request(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        try:
            response = await self._http.request(method, path, **_body(body))
        except httpx.TransportError as exc:
            raise ConsoleError(f"cannot reach the console at {self.api_url}: {exc}") from exc
        raise_for_response(response)
        return response.json()

    async def health(self) -> dict[str, str]:
        result: dict[str, str] = await self._request("GET", "/health")
        return result

    async def state(self) -> dict[str, Any]:
        result: dict[str, Any] = await self._request("GET", "/state")
        return result

    async def config(self) -> dict[str, Any]:
        result: dict[str, Any] = await self._request("GET", "/config")
        return result

    async def set_config(self, **changes: float | str) -> dict[str, Any]:
        result: dict[str, Any] = await self._request("PATCH", "/config", dict(changes))
        return result

    async def move(
        self,
        target_um: float | None = None,
        by_um: float | None = None,
        wait: bool = True,
        timeout_s: float = 10.0,
    ) -> dict[str, Any]:
        """See ConsoleClient.move."""
        accepted = await self._request("POST", "/move", _move_body(target_um, by_um))
        if not wait:
            return {"move_id": accepted["move_id"]}
        return await self.wait_move(accepted["move_id"], timeout_s)

    async def move_status(self, move_id: str) -> dict[str, Any]:
        result: dict[str, Any] = await self._request("GET", f"/moves/{move_id}")
        return result

    async def wait_move(self, move_id: str, timeout_s: float = 10.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            record = await self.move_status(move_id)
            if _finished(record):
                return _result(record)
            if time.monotonic() > deadline:
                raise MoveTimeout(record, timeout_s)
            await asyncio.sleep(POLL_S)

    async def jog(
        self, step_um: float, wait: bool = True, timeout_s: float = 10.0
    ) -> dict[str, Any]:
        accepted = await self._request("POST", "/jog", {"step_um": step_um})
        if not wait:
            return {"move_id": accepted["move_id"]}
        return await self.wait_move(accepted["move_id"], timeout_s)

    async def jog_continuous(self, velocity_um_s: float) -> None:
        await self._request("POST", "/jog/continuous", {"velocity_um_s": velocity_um_s})

    async def jog_stop(self) -> None:
        await self._request("POST", "/jog/stop")

    async def stop(self) -> None:
        await self._request("POST", "/stop")

    async def estop(self) -> None:
        await self._request("POST", "/estop")

    async def reset(self) -> None:
        await self._request("POST", "/reset")

    async def lease(self) -> dict[str, Any]:
        result: dict[str, Any] = await self._request("GET", "/lease")
        return result

    async def acquire(self, takeover: bool = False) -> dict[str, Any]:
        result: dict[str, Any] = await self._request(
            "POST", "/lease/takeover" if takeover else "/lease"
        )
        return result

    async def release(self) -> dict[str, Any]:
        result: dict[str, Any] = await self._request("DELETE", "/lease")
        return result

    async def runs(self) -> list[dict[str, Any]]:
        result: list[dict[str, Any]] = await self._request("GET", "/runs")
        return result

    async def latest_run(self, timeout_s: float = 10.0) -> dict[str, Any] | None:
        """See ConsoleClient.latest_run."""
        deadline = time.monotonic() + timeout_s
        while True:
            runs = await self.runs()
            if not runs or runs[-1]["ended_wall"] is not None:
                return runs[-1] if runs else None
            if time.monotonic() > deadline:
                raise ConsoleError(f"run {runs[-1]['run_id']} still recording after {timeout_s} s")
            await asyncio.sleep(0.1)

    async def run_telemetry(self, run_id: str) -> dict[str, np.ndarray]:
        try:
            response = await self._http.get(f"/runs/{run_id}/telemetry.csv")
        except httpx.TransportError as exc:
            raise ConsoleError(f"cannot reach the console at {self.api_url}: {exc}") from exc
        raise_for_response(response)
        return parse_telemetry_csv(response.text)

    async def telemetry(self, open_timeout_s: float = 10.0) -> AsyncIterator[dict[str, Any]]:
        """Live samples from /ws/telemetry (see ConsoleClient.telemetry)."""
        url = _ws_url(self.api_url, "/ws/telemetry")
        async with websockets.connect(url, open_timeout=open_timeout_s) as ws:
            async for message in ws:
                for sample in _samples(message):
                    yield sample
