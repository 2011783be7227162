"""Real console servers for the client tests (the API tests' `Server`: `piezo-console serve` as a
subprocess on 127.0.0.1, port 0), driven only through `backend.client`."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from backend.client import ConsoleClient
from tests.api.conftest import Server


def wait_at_rest(client: ConsoleClient, timeout_s: float = 10.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        state = client.state()
        if state["mode"] in ("idle", "holding"):
            return state
        if time.monotonic() > deadline:
            raise AssertionError(f"not at rest within {timeout_s} s: {state}")
        time.sleep(0.02)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server per test module; each test leaves the stage at rest with no lease held."""
    server = Server(tmp_path_factory.mktemp("client-console"), "--no-viser")
    yield server
    server.terminate()


@pytest.fixture
def console(server: Server) -> Iterator[ConsoleClient]:
    with ConsoleClient(server.base_url) as client:
        state = client.state()
        if state["mode"] in ("estop", "fault"):
            client.reset()
        client.set_config(soft_min_um=-5.0, soft_max_um=485.0, tolerance_nm=10.0)
        wait_at_rest(client)
        yield client
        client.stop()
        client.release()


@pytest.fixture
def token_server(tmp_path: Path) -> Iterator[Server]:
    server = Server(tmp_path, "--no-viser", "--token", "s3cret")
    yield server
    server.terminate()
