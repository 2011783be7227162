"""Every call of the API, written once in `_Calls` as a generator of the requests and pauses it
needs, for the synchronous and the asyncio client to carry out (backend.client)."""

from __future__ import annotations

import asyncio
import contextlib
import copy
import csv
import io
import json
import threading
import time
from collections.abc import Awaitable, Callable, Generator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Concatenate, Generic, ParamSpec, Self, TypeVar, overload

import httpx
import numpy as np

from backend.client.errors import ConsoleError, MoveFailed, MoveTimeout, raise_for_response
from backend.records import MoveStatus

if TYPE_CHECKING:
    from backend.client import AsyncConsoleClient, ConsoleClient

API_PREFIX = "/api/v1"
DEFAULT_CLIENT_ID = "python-client"
LEASE_HEADER = "X-Lease-Token"
POLL_S = 0.02
_RUNNING = frozenset(s for s in MoveStatus if s.running)  # only settled is success, once ended
INTEGER_COLUMNS = ("seq",)
TEXT_COLUMNS = ("mode",)


# --- what a call needs: requests and pauses ---------------------------------------------------
@dataclass(frozen=True, slots=True)
class _Request:
    method: str
    path: str
    body: dict[str, Any] | None = None
    text: bool = False  # the answer's text instead of its JSON


@dataclass(frozen=True, slots=True)
class _Pause:
    seconds: float


_Step = _Request | _Pause
T = TypeVar("T")
P = ParamSpec("P")
Steps = Generator[_Step, Any, T]


class _Session:
    """What one client keeps between requests: its address, name, and the lease token."""

    def __init__(self, base_url: str, token: str | None, client_id: str) -> None:
        base = base_url.rstrip("/")
        self.api_url = base if base.endswith(API_PREFIX) else base + API_PREFIX
        self.token = token
        self.client_id = client_id
        self.lease_token: str | None = None
        self.sync_gate = threading.Lock()  # see gated(); one each for the two kinds of client
        self.async_gate = asyncio.Lock()
        self.headers = {"X-Client-Id": client_id}
        if token is not None:
            self.headers["Authorization"] = f"Bearer {token}"

    def request_args(self, request: _Request) -> dict[str, Any]:
        headers = dict(self.headers)
        if self.lease_token is not None:
            headers[LEASE_HEADER] = self.lease_token
        args: dict[str, Any] = {"headers": headers}
        if request.body is not None:
            # NaN and infinity are sent as written (httpx would refuse them) so that the
            # server, not the client, says why they are refused.
            args["content"] = json.dumps(request.body)
            headers["Content-Type"] = "application/json"
        return args

    def answer(self, request: _Request, response: httpx.Response) -> Any:
        granted = response.headers.get(LEASE_HEADER)
        if granted:
            self.lease_token = granted
        raise_for_response(response)
        if request.text:
            return response.text
        data = response.json()
        if isinstance(data, dict) and isinstance(data.get("lease_token"), str):
            self.lease_token = data["lease_token"]
        return data

    def gated(self, request: _Request) -> bool:
        """Whether this request waits its turn at the lease gate: a command (it may take the
        lease) while this client holds no token. Two axes of one IOC sent their first moves at
        once, both without a token; the server gave the lease to one and refused the other as
        "another console has control", by its own client. One at a time, the second goes with
        the token the first brought back. Never a stop or an e-stop: they wait for nothing."""
        return (
            self.lease_token is None
            and request.method != "GET"
            and not request.path.endswith(("/stop", "/estop"))
        )

    def unreachable(self, exc: Exception) -> ConsoleError:
        return ConsoleError(f"cannot reach the console at {self.api_url}: {exc}")

    def ws_url(self, path: str) -> str:
        url = self.api_url
        if url.startswith("https://"):
            return "wss://" + url.removeprefix("https://") + path
        return "ws://" + url.removeprefix("http://") + path

    def ws_headers(self) -> dict[str, str]:
        return {k: v for k, v in self.headers.items() if k == "Authorization"}


class _Call(Generic[P, T]):
    """A call of the API written once as steps: on a ConsoleClient it runs and returns T, on an
    AsyncConsoleClient it returns an awaitable of T."""

    def __init__(self, steps: Callable[Concatenate[Any, P], Steps[T]]) -> None:
        self._steps = steps
        self.__doc__ = steps.__doc__
        self.__name__ = steps.__name__

    @overload
    def __get__(self, client: ConsoleClient, owner: type | None = None) -> Callable[P, T]: ...

    @overload
    def __get__(
        self, client: AsyncConsoleClient, owner: type | None = None
    ) -> Callable[P, Awaitable[T]]: ...

    @overload
    def __get__(self, client: None, owner: type | None = None) -> Self: ...

    def __get__(self, client: Any, owner: type | None = None) -> Any:
        if client is None:
            return self
        steps = self._steps

        def call(*args: P.args, **kwargs: P.kwargs) -> Any:
            return client._carry_out(steps(client, *args, **kwargs))

        call.__doc__ = steps.__doc__
        call.__name__ = steps.__name__
        return call


def _move_body(target_um: float | None, by_um: float | None) -> dict[str, float]:
    if target_um is not None and by_um is None:
        return {"target_um": target_um}
    if by_um is not None and target_um is None:
        return {"by_um": by_um}
    raise ValueError("give exactly one of target_um and by_um")


def _finished(record: dict[str, Any]) -> bool:
    """A move is done when it left queued/moving and, if it settled, its metrics are in (the
    server computes them a fraction of a second after the move ends)."""
    status = record.get("status")
    if status in _RUNNING:
        return False
    return status != MoveStatus.SETTLED or record.get("metrics") is not None


def _result(record: dict[str, Any]) -> dict[str, Any]:
    if record.get("status") != MoveStatus.SETTLED:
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


def _samples(message: str | bytes) -> tuple[list[dict[str, Any]], str | None]:
    """A telemetry message's samples, each with its "axis", and the acknowledgement to send
    once they are read."""
    data = json.loads(message)
    axis = data.get("axis")
    samples: list[dict[str, Any]] = data.get("samples", [])
    for sample in samples:
        sample["axis"] = axis
    ack = json.dumps({"ack": samples[-1]["seq"], "axis": axis}) if samples else None
    return samples, ack


def _telemetry_path(axes: list[str] | None) -> str:
    return "/ws/telemetry?ack=1" + (f"&axes={','.join(axes)}" if axes else "")


# --- every call, once -------------------------------------------------------------------------
class _Calls:
    """The API's calls as steps; ConsoleClient and AsyncConsoleClient carry them out."""

    _session: _Session
    _http_class: type[httpx.Client] | type[httpx.AsyncClient]

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        client_id: str = DEFAULT_CLIENT_ID,
        timeout_s: float = 10.0,
        release_on_close: bool = True,
    ) -> None:
        self._session = _Session(base_url, token, client_id)
        self.release_on_close = release_on_close
        self._http = self._http_class(base_url=self._session.api_url, timeout=timeout_s)

    _axis: str | None = None  # an axis view (axis()): its routes are under /axes/{name}
    _view = False

    def _at(self, path: str) -> str:
        return path if self._axis is None else f"/axes/{self._axis}{path}"

    def axis(self, name: str) -> Self:
        """The same client acting on one axis: `console.axis("y").move(target_um=100)`.
        It shares this client's connection and lease; closing it closes nothing. Without
        it, a client acts on the first axis (stop() and reset(): on every axis)."""
        view = copy.copy(self)
        view._axis = name
        view._view = True
        return view

    @property
    def axis_name(self) -> str | None:
        """The axis this view acts on (None: the console's first axis)."""
        return self._axis

    @property
    def api_url(self) -> str:
        return self._session.api_url

    @property
    def client_id(self) -> str:
        return self._session.client_id

    @property
    def lease_token(self) -> str | None:
        """The control lease's token while this client holds it (None before it took it)."""
        return self._session.lease_token

    # state and configuration
    @_Call
    def health(self) -> Steps[dict[str, Any]]:
        """{"status": "ok"} when the server answers (and, to a reader, its "data_dir")."""
        return (yield _Request("GET", "/health"))

    @_Call
    def state(self) -> Steps[dict[str, Any]]:
        """The latest 1 kHz sample: mode, position_um, target_um, error_nm, in_position,
        vcm_voltage_v, pzt_voltage_v, coil_current_a, fault, time_s (stage time, s), ..."""
        return (yield _Request("GET", self._at("/state")))

    @_Call
    def diagnostics(self) -> Steps[dict[str, Any]]:
        """The control loop's timing and health: lateness of each exchange behind its
        deadline, exchanges that brought more than one reading, the board's link, ..."""
        return (yield _Request("GET", self._at("/diagnostics")))

    @_Call
    def config(self) -> Steps[dict[str, Any]]:
        """Soft limits (um), tolerance (nm), move timeout (s), following-error limit (um),
        controller, and the sensor's range (um)."""
        return (yield _Request("GET", self._at("/config")))

    @_Call
    def set_config(self, **changes: float | str) -> Steps[dict[str, Any]]:
        """PATCH /config with the given keys (soft_min_um, soft_max_um, tolerance_nm,
        move_timeout_s, following_error_um, controller); returns the new configuration.
        Limits that exclude where the stage is, or the target of a move under way, raise
        ConflictError saying so."""
        return (yield _Request("PATCH", self._at("/config"), dict(changes)))

    # motion
    @_Call
    def move(
        self,
        target_um: float | None = None,
        by_um: float | None = None,
        wait: bool = True,
        timeout_s: float = 10.0,
    ) -> Steps[dict[str, Any]]:
        """Move to target_um (absolute, um) or by by_um (relative to the current target, um).

        With wait (the default), polls the move until it ends and returns its metrics (rough_s
        and settle_s in s, final_error_nm, overshoot_um, pulses, settled, ...) plus move_id;
        raises MoveFailed if it ended without settling and MoveTimeout after timeout_s.
        Without wait, returns {"move_id": ...} at once.
        """
        accepted = yield _Request("POST", self._at("/move"), _move_body(target_um, by_um))
        if not wait:
            return {"move_id": accepted["move_id"]}
        return (yield from self._wait(accepted["move_id"], timeout_s))

    @_Call
    def move_all(
        self, targets_um: dict[str, float], wait: bool = True, timeout_s: float = 10.0
    ) -> Steps[dict[str, Any]]:
        """A coordinated move: every axis named to its target (um), all starting at the same
        tick; nothing moves if any target or axis is refused. With wait (the default), polls
        until every axis has ended and returns the record: all_settled_s (from the common
        start until the last axis settled), start_spread_ms, and each axis's metrics under
        "axes"; raises MoveFailed if any axis did not settle. Without wait: {"move_id": ...}."""
        accepted = yield _Request("POST", "/moves", {"targets_um": dict(targets_um)})
        move_id = accepted["move_id"]
        if not wait:
            return {"move_id": move_id}
        deadline = time.monotonic() + timeout_s
        while True:
            record = yield _Request("GET", f"/moves/{move_id}")
            if all(_finished(m) for m in record["axes"].values()):
                if record["status"] != MoveStatus.SETTLED:
                    raise MoveFailed(record)
                return dict(record)
            if time.monotonic() > deadline:
                raise MoveTimeout(record, timeout_s)
            yield _Pause(POLL_S)

    @_Call
    def axes(self) -> Steps[list[dict[str, Any]]]:
        """Every axis of the console, in its configured order: name, stage, config, state."""
        return (yield _Request("GET", "/axes"))

    @_Call
    def move_status(self, move_id: str) -> Steps[dict[str, Any]]:
        """The move's record: status (queued, moving, settled, superseded, stopped, failed),
        target_um, start_um, reason, command_latency_ms, metrics (None until finished)."""
        return (yield _Request("GET", self._at(f"/moves/{move_id}")))

    @_Call
    def wait_move(self, move_id: str, timeout_s: float = 10.0) -> Steps[dict[str, Any]]:
        """Wait for a move started without waiting; returns its metrics as move() does."""
        return (yield from self._wait(move_id, timeout_s))

    def _wait(self, move_id: str, timeout_s: float) -> Steps[dict[str, Any]]:
        deadline = time.monotonic() + timeout_s
        while True:
            record = yield _Request("GET", self._at(f"/moves/{move_id}"))
            if _finished(record):
                return _result(record)
            if time.monotonic() > deadline:
                raise MoveTimeout(record, timeout_s)
            yield _Pause(POLL_S)

    @_Call
    def jog(
        self, step_um: float, wait: bool = True, timeout_s: float = 10.0
    ) -> Steps[dict[str, Any]]:
        """A tweak: a relative move of step_um (um). Waits and returns metrics as move()."""
        accepted = yield _Request("POST", self._at("/jog"), {"step_um": step_um})
        if not wait:
            return {"move_id": accepted["move_id"]}
        return (yield from self._wait(accepted["move_id"], timeout_s))

    @_Call
    def jog_continuous(self, velocity_um_s: float) -> Steps[None]:
        """Jog at velocity_um_s (um/s); it stops by itself unless renewed within 0.5 s."""
        yield _Request("POST", self._at("/jog/continuous"), {"velocity_um_s": velocity_um_s})

    @_Call
    def jog_stop(self) -> Steps[None]:
        """End a continuous jog (the stage stops and holds)."""
        yield _Request("POST", self._at("/jog/stop"))

    @_Call
    def stop(self) -> Steps[None]:
        """Halt and hold. Any client may stop the stage."""
        yield _Request("POST", self._at("/stop"))

    @_Call
    def estop(self) -> Steps[None]:
        """Both drives to zero, latched until reset(). Any client may e-stop the stage."""
        yield _Request("POST", "/estop")

    @_Call
    def reset(self) -> Steps[None]:
        """Clear a fault or an e-stop; the stage comes back idle."""
        yield _Request("POST", self._at("/reset"))

    # commissioning
    @_Call
    def commission(self, wait: bool = True, timeout_s: float = 180.0) -> Steps[dict[str, Any]]:
        """Measure the axis's stage and tune its controller to it (see the console's README);
        with wait, until it has ended: {"state": "done" | "failed" | "stopped", "message",
        "steps": each fit, "profile": the file written, "model": "commissioned" or "nominal"}."""
        job = yield _Request("POST", self._at("/commission"))
        if not wait:
            return job
        deadline = time.monotonic() + timeout_s
        while job["state"] == "running":
            if time.monotonic() > deadline:
                raise ConsoleError(f"commissioning still running after {timeout_s:g} s: {job}")
            yield _Pause(0.25)
            job = yield _Request("GET", self._at("/commission"))
        return job

    @_Call
    def commission_status(self) -> Steps[dict[str, Any]]:
        """The axis's last commissioning: progress, or its result."""
        return (yield _Request("GET", self._at("/commission")))

    @_Call
    def commission_cancel(self) -> Steps[dict[str, Any]]:
        """Stop commissioning: drives to zero, the table held, the model before kept."""
        return (yield _Request("POST", self._at("/commission/cancel")))

    # the control lease
    @_Call
    def lease(self) -> Steps[dict[str, Any]]:
        """Who holds control: {"holder": client id or None, "since_s": s or None}."""
        return (yield _Request("GET", "/lease"))

    @_Call
    def acquire(self, takeover: bool = False) -> Steps[dict[str, Any]]:
        """Take the control lease (from whoever holds it, with takeover; audited). The token
        it returns is kept and sent with every later command."""
        return (yield _Request("POST", "/lease/takeover" if takeover else "/lease"))

    @_Call
    def release(self) -> Steps[dict[str, Any]]:
        """Give the control lease back."""
        info = yield _Request("DELETE", "/lease")
        self._session.lease_token = None
        return info

    def _own_axes(self) -> list[str] | None:
        return [self._axis] if self._axis is not None else None

    def _give_back(self) -> Steps[None]:
        """On close: give the lease back if this client took it (a lease since taken over
        by someone else is theirs: the server refuses, and that is fine)."""
        if self._session.lease_token is None:
            return
        with contextlib.suppress(ConsoleError):  # gone, or the lease is no longer ours
            yield _Request("DELETE", "/lease")
        self._session.lease_token = None

    # recorded runs
    @_Call
    def runs(self) -> Steps[list[dict[str, Any]]]:
        """Every recorded motion, oldest first: run_id, started_wall, ended_wall (None while
        recording), samples, status ("recording", "complete", or "interrupted": cut short
        by a crash), bytes."""
        return (yield _Request("GET", self._at("/runs")))

    @_Call
    def latest_run(self, timeout_s: float = 10.0) -> Steps[dict[str, Any] | None]:
        """The newest run once its recording has ended (one second after the stage came to
        rest), or None if nothing was recorded yet. Call it before a move, so the move starts
        a run of its own, and after it, to get that run."""
        deadline = time.monotonic() + timeout_s
        while True:
            runs = yield _Request("GET", self._at("/runs"))
            if not runs or runs[-1]["ended_wall"] is not None:
                return runs[-1] if runs else None
            if time.monotonic() > deadline:
                raise ConsoleError(f"run {runs[-1]['run_id']} still recording after {timeout_s} s")
            yield _Pause(0.1)

    @_Call
    def run_telemetry(self, run_id: str) -> Steps[dict[str, np.ndarray]]:
        """A recorded run's 1 kHz telemetry as numpy arrays, one per CSV column."""
        text = yield _Request("GET", f"/runs/{run_id}/telemetry.csv", text=True)
        return parse_telemetry_csv(text)
