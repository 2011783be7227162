"""The whole console on the emulator: `piezo-console serve --stage tcp://...` (and serial) as a
subprocess, the paper scenario's moves through the HTTP API, settled within 10 nm."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from backend.benchmarks.harness import REPO
from tests.api.conftest import (
    TOLERANCE_NM,
    Server,
    get_state,
    move_and_settle,
    wait_for_state,
)
from tests.device.conftest import Emulator

pytestmark = pytest.mark.timeout(120)
SERVE = (sys.executable, "-m", "backend.cli", "serve", "--port", "0", "--no-viser")


def test_the_paper_scenario_settles_within_10_nm_on_the_emulator(
    start_emulator: Callable[..., Emulator],
    start_server: Callable[..., Server],
    tmp_path: Path,
    link: str,
) -> None:
    emulator = start_emulator("--lockstep", "--serial", "--watchdog-ms", "1000")
    server = start_server(tmp_path, "--stage", emulator.url(link), "--no-viser")
    assert f"stage: {emulator.url(link)}" in "".join(server.stdout)
    with server.client() as client:
        for target_um in (450.0, 200.0):  # the paper's Fig. 10 moves
            record = move_and_settle(client, target_um=target_um)
            assert abs(record["metrics"]["final_error_nm"]) <= TOLERANCE_NM, record
        state = get_state(client)
        assert state["mode"] == "holding" and abs(state["position_um"] - 200.0) <= 0.01
        # A fault injected through the console's own API reaches the board and comes back.
        assert client.post("/sim/faults", json={"fault": "sensor_dropout"}).status_code == 202
        state = wait_for_state(
            client,
            lambda s: s["mode"] == "fault" and s["vcm_voltage_v"] == 0,
            5.0,
            "faulted with the drive at zero",
        )
        assert "sensor missing" in state["fault"] and state["position_um"] is None


def test_serve_exits_2_with_one_line_on_a_bad_stage(tmp_path: Path) -> None:
    for stage, words in [
        ("ftp://x", "expected sim, tcp://HOST:PORT or serial:///dev/DEVICE"),
        ("tcp://127.0.0.1:1", "cannot reach the stage at tcp://127.0.0.1:1"),
        ("serial:///dev/no-such-tty", "cannot reach the stage"),
    ]:
        done = subprocess.run(
            [*SERVE, "--stage", stage, "--data-dir", str(tmp_path / "d")],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert done.returncode == 2, done
        assert done.stderr.count("\n") == 1 and words in done.stderr, done.stderr
