"""Real console servers for the API tests: `piezo-console serve` as a subprocess on 127.0.0.1,
started by the harness the benchmarks use (backend.benchmarks.harness). Teardown sends SIGTERM
and waits, and kills the process only if it hangs.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from backend.benchmarks.harness import Console, stopping

CLIENT_ID = "operator"
REST_MODES = ("idle", "holding")
# "Within 10 nm" as the loop judges it (one sensor step), whatever the float rounding.
TOLERANCE_NM = 10.0 * (1 + 1e-6)
TOLERANCE_UM = TOLERANCE_NM * 1e-3
MODES = ("idle", "rough", "precision", "holding", "jogging", "stopping", "fault", "estop")


class Server(Console):
    """One `piezo-console serve` process (backend.benchmarks.harness), with HTTP clients of
    its API."""

    def client(
        self, client_id: str | None = CLIENT_ID, *, keep_lease: bool = True, **headers: str
    ) -> httpx.Client:
        """An HTTP client of the API as client_id. With keep_lease, it does what the page and
        the Python client do: keeps the lease token the server grants (X-Lease-Token in an
        answer, or lease_token in a body) and sends it with every later request."""
        if client_id is not None:
            headers["X-Client-Id"] = client_id
        client = httpx.Client(base_url=f"{self.base_url}/api/v1", headers=headers, timeout=10.0)
        if keep_lease:
            client.event_hooks["response"] = [lambda r: _keep_lease(client, r)]
        return client


def _keep_lease(client: httpx.Client, response: httpx.Response) -> None:
    token = response.headers.get("x-lease-token")
    if token is None and response.request.url.path.endswith("/lease"):
        response.read()
        with contextlib.suppress(ValueError):
            token = response.json().get("lease_token")
    if token:
        client.headers["X-Lease-Token"] = token


# --- helpers the tests share ------------------------------------------------------------------
def get_state(client: httpx.Client) -> dict[str, Any]:
    response = client.get("/state")
    assert response.status_code == 200, response.text
    state: dict[str, Any] = response.json()
    return state


def wait_for_state(
    client: httpx.Client,
    predicate: Callable[[dict[str, Any]], bool],
    timeout_s: float,
    what: str,
) -> dict[str, Any]:
    """Poll GET /state until predicate holds; fail with the last state after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while True:
        state = get_state(client)
        if predicate(state):
            return state
        if time.monotonic() > deadline:
            raise AssertionError(f"not {what} within {timeout_s} s; last state {state}")
        time.sleep(0.01)


def wait_for_move(client: httpx.Client, move_id: str, timeout_s: float = 10.0) -> dict[str, Any]:
    """Poll GET /moves/{id} until the move finished and, if it settled, its metrics are in."""
    deadline = time.monotonic() + timeout_s
    while True:
        response = client.get(f"/moves/{move_id}")
        assert response.status_code == 200, response.text
        record: dict[str, Any] = response.json()
        finished = record["status"] not in ("queued", "moving")
        if finished and (record["status"] != "settled" or record["metrics"] is not None):
            return record
        if time.monotonic() > deadline:
            raise AssertionError(f"move {move_id} not finished within {timeout_s} s: {record}")
        time.sleep(0.02)


def move(client: httpx.Client, **body: float) -> str:
    response = client.post("/move", json=body)
    assert response.status_code == 202, response.text
    move_id: str = response.json()["move_id"]
    return move_id


def move_and_settle(client: httpx.Client, **body: float) -> dict[str, Any]:
    record = wait_for_move(client, move(client, **body))
    # The whole record as text (a dict is cut short in the report): its reason and metrics.
    assert record["status"] == "settled", json.dumps(record)
    return record


def bring_to_rest(client: httpx.Client) -> dict[str, Any]:
    """Whatever the last test left: clear an e-stop or fault, stop, and wait for rest."""
    state = get_state(client)
    if state["mode"] in ("estop", "fault"):
        assert client.post("/reset").status_code == 202
        state = wait_for_state(client, lambda s: s["mode"] == "idle", 5.0, "idle after reset")
    if state["mode"] not in REST_MODES:
        assert client.post("/stop").status_code == 202
    return wait_for_state(client, lambda s: s["mode"] in REST_MODES, 10.0, "at rest")


# --- fixtures ---------------------------------------------------------------------------------
@pytest.fixture
def start_server() -> Iterator[Callable[..., Server]]:
    """Start servers on a given data dir (fresh state); all are stopped at teardown."""
    with stopping(Server) as start:
        yield start


@pytest.fixture
def server(start_server: Callable[..., Server], tmp_path: Path) -> Server:
    """A fresh server of its own, for tests that need a known state from the start."""
    return start_server(tmp_path)


@pytest.fixture
def token_server(start_server: Callable[..., Server], tmp_path: Path) -> Server:
    return start_server(tmp_path, "--token", "secret")


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server for a module's tests that leave it at rest: they share its startup cost.
    Per module, not per session: an idle console's loop takes a quarter of a core, and a
    worker of the parallel suite would keep one for the whole run."""
    server = Server(tmp_path_factory.mktemp("shared-console"))
    yield server
    server.terminate()


@pytest.fixture
def api(shared_server: Server) -> Iterator[httpx.Client]:
    """A client of the shared server (as 'operator'), the stage at rest and the default config."""
    with shared_server.client() as client:
        # Each test's client is a console of its own: it takes the lease from the last one.
        assert client.post("/lease/takeover").status_code == 200
        bring_to_rest(client)
        defaults = {"soft_min_um": -5.0, "soft_max_um": 485.0, "tolerance_nm": 10.0}
        response = client.patch("/config", json=defaults)
        assert response.status_code == 200, response.text
        yield client
