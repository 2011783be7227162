"""The control loop in its own process, seen through the API: whatever happens to it (killed,
hung, an e-stop it does not take) the drives end at zero, the fault is latched and names the
cause, the state stays readable with valid values, and E-STOP and Reset work. And when the
server itself dies, its loop process ends with the drives at zero."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.sync.client import connect

from tests.api.conftest import (
    Server,
    get_state,
    move,
    move_and_settle,
    wait_for_state,
)

pytestmark = pytest.mark.timeout(120)


def _assert_valid(state: dict[str, Any]) -> None:
    """Every number finite or null, the mode one of the modes, JSON without NaN."""
    json.dumps(state, allow_nan=False)
    for key, value in state.items():
        if isinstance(value, float):
            assert math.isfinite(value), (key, value)
    assert state["mode"] in (
        "idle",
        "rough",
        "precision",
        "holding",
        "jogging",
        "stopping",
        "fault",
        "estop",
    )


def _loop_pid(client: httpx.Client) -> int:
    return int(client.get("/diagnostics").json()["loop_pid"])


def _telemetry_answers(server: Server) -> dict[str, Any]:
    with connect(f"{server.ws_url}/api/v1/ws/telemetry", open_timeout=10) as ws:
        message = json.loads(ws.recv(timeout=5.0))
    assert message["samples"], message
    return message["samples"][-1]  # type: ignore[no-any-return]


def _until_loop_back(client: httpx.Client, old_pid: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        diag = client.get("/diagnostics").json()
        if diag["loop_alive"] and diag["loop_pid"] != old_pid:
            return
        assert time.monotonic() < deadline, f"no new loop process: {diag}"
        time.sleep(0.05)


def test_a_killed_loop_process_is_a_latched_fault_and_reset_brings_control_back(
    server: Server,
) -> None:
    with server.client() as client:
        move_and_settle(client, target_um=120.0)
        pid = _loop_pid(client)
        moving = move(client, target_um=300.0)
        time.sleep(0.05)
        os.kill(pid, signal.SIGKILL)
        state = wait_for_state(client, lambda s: s["mode"] == "fault", 5.0, "in fault")
        assert "killed by SIGKILL" in state["fault"], state
        _assert_valid(state)
        assert client.get("/health").status_code == 200
        record = client.get(f"/moves/{moving}").json()
        assert record["status"] == "failed" and "SIGKILL" in record["reason"], record
        _until_loop_back(client, pid)
        state = get_state(client)
        _assert_valid(state)
        assert state["mode"] == "fault" and "killed by SIGKILL" in state["fault"]
        assert state["vcm_voltage_v"] == 0.0  # the new loop starts latched, drives at zero
        assert _telemetry_answers(server)["mode"] == "fault"
        refused = client.post("/move", json={"target_um": 200.0})
        assert refused.status_code == 409 and "SIGKILL" in refused.json()["detail"]
        assert client.post("/reset").status_code == 202
        record = move_and_settle(client, target_um=200.0)
        assert abs(record["metrics"]["final_error_nm"]) <= 10.0 + 1e-6


def test_a_hung_loop_is_seen_within_a_fraction_of_a_second_and_replaced_latched(
    server: Server,
) -> None:
    """SIGSTOP: the process is there, its loop does not tick (as when the integrator hung:
    /health said ok, /diagnostics loop_alive, E-STOP did nothing)."""
    with server.client() as client:
        move_and_settle(client, target_um=150.0)
        pid = _loop_pid(client)
        os.kill(pid, signal.SIGSTOP)
        stopped = time.monotonic()
        try:
            state = wait_for_state(client, lambda s: s["mode"] == "fault", 5.0, "in fault")
        finally:
            with contextlib.suppress(ProcessLookupError):  # killed by then, most likely
                os.kill(pid, signal.SIGCONT)
        assert time.monotonic() - stopped < 2.0
        match = re.search(r"control loop stopped ticking: no exchange for (\d+) ms", state["fault"])
        assert match, state
        assert int(match.group(1)) < 500  # seen at 50 ms, give or take a busy machine
        _assert_valid(state)
        diag = client.get("/diagnostics").json()
        assert diag["loop_lost"] and "stopped ticking" in diag["loop_lost"]
        _until_loop_back(client, pid)
        assert get_state(client)["mode"] == "fault"
        assert client.post("/reset").status_code == 202
        move_and_settle(client, target_um=160.0)


FREEZER = Path("/sys/fs/cgroup/freezer")  # cgroup v1's freezer, as `docker pause` uses


@contextlib.contextmanager
def _frozen(pid: int) -> Iterator[None]:
    """The process frozen in a cgroup of its own (not stopped: no signal, and it does not
    run), then thawed and put back."""
    if not (FREEZER / "cgroup.procs").is_file():
        pytest.fail(f"{FREEZER} is missing: this test needs cgroup v1's freezer (root)")
    group = FREEZER / f"piezo-test-{os.getpid()}-{pid}"
    group.mkdir()
    try:
        (group / "cgroup.procs").write_text(str(pid))
        (group / "freezer.state").write_text("FROZEN")
        deadline = time.monotonic() + 5.0
        while (group / "freezer.state").read_text().strip() != "FROZEN":
            assert time.monotonic() < deadline, "the loop process did not freeze"
            time.sleep(0.001)
        yield
    finally:
        (group / "freezer.state").write_text("THAWED")
        with contextlib.suppress(OSError):  # gone already
            (FREEZER / "cgroup.procs").write_text(str(pid))
        group.rmdir()


def test_a_simulators_loop_the_machine_does_not_run_for_a_second_is_no_fault(
    server: Server,
) -> None:
    """The simulated table moves only when its loop ticks: a loop the machine does not run for
    0.9 s (frozen, as `docker pause` does; beside the parallel suite one went 939 ms without a
    tick) is not hung. No fault, no new loop process, and the next move settles."""
    with server.client() as client:
        move_and_settle(client, target_um=150.0)
        pid = _loop_pid(client)
        with _frozen(pid):
            before = get_state(client)["time_s"]
            time.sleep(0.9)
            state = get_state(client)
            assert state["time_s"] == before  # the stage's clock stood still: no tick
            assert Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1][0] == "D"
        # Ticking again: a watchdog that judged the silence after it ended is seen too.
        state = wait_for_state(
            client, lambda s: s["time_s"] > state["time_s"] + 0.1, 5.0, "ticking again"
        )
        assert state["mode"] in ("holding", "idle"), state
        diag = client.get("/diagnostics").json()
        assert diag["loop_pid"] == pid and diag["loop_restarts"] == 0, diag
        record = move_and_settle(client, target_um=160.0)
        assert abs(record["metrics"]["final_error_nm"]) <= 10.0 + 1e-6


def test_estop_works_when_the_loop_is_hung(server: Server) -> None:
    with server.client() as client:
        move_and_settle(client, target_um=150.0)
        pid = _loop_pid(client)
        move(client, target_um=400.0)
        time.sleep(0.03)
        os.kill(pid, signal.SIGSTOP)
        try:
            assert client.post("/estop").status_code == 202
            state = wait_for_state(
                client, lambda s: s["mode"] in ("fault", "estop"), 5.0, "latched"
            )
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        assert "e-stop" in state["fault"] or "stopped ticking" in state["fault"], state
        _until_loop_back(client, pid)
        state = get_state(client)
        assert state["mode"] in ("fault", "estop") and state["vcm_voltage_v"] == 0.0
        assert client.post("/reset").status_code == 202
        wait_for_state(client, lambda s: s["mode"] == "idle", 5.0, "idle")


def test_the_state_is_valid_in_every_mode(server: Server) -> None:
    with server.client() as client:
        seen = set()
        _assert_valid(get_state(client))
        moving = move(client, target_um=300.0)
        for _ in range(200):
            state = get_state(client)
            _assert_valid(state)
            seen.add(state["mode"])
            time.sleep(0.002)
        client.post("/estop")
        state = wait_for_state(client, lambda s: s["mode"] == "estop", 2.0, "estop")
        _assert_valid(state)
        assert state["error_nm"] is None and state["target_um"] is None  # no stale target
        assert client.get(f"/moves/{moving}").json()["status"] in ("failed", "settled")
        client.post("/reset")
        client.post("/sim/faults", json={"fault": "sensor_dropout"})
        state = wait_for_state(client, lambda s: s["mode"] == "fault", 2.0, "fault")
        _assert_valid(state)
        assert state["position_um"] is None and state["error_nm"] is None
        assert _telemetry_answers(server)["position_um"] is None
        client.delete("/sim/faults")
        assert client.post("/reset").status_code == 202
        assert {"rough", "precision", "holding"} & seen


def test_when_the_server_dies_its_loop_process_ends(
    start_server: Callable[..., Server], tmp_path: Path
) -> None:
    server = start_server(tmp_path)
    with server.client() as client:
        move_and_settle(client, target_um=100.0)
        pid = _loop_pid(client)
        move(client, target_um=400.0)
    server.kill()  # SIGKILL: no shutdown of its own
    deadline = time.monotonic() + 5.0
    while _alive(pid):
        assert time.monotonic() < deadline, "the loop process outlived its server"
        time.sleep(0.02)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie waiting for its reaper counts as gone.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def test_a_stop_sent_after_a_move_wins_though_the_loop_reads_both_in_one_tick(
    server: Server,
) -> None:
    """The loop is held (SIGSTOP) while the move and then the Stop are accepted, so that it
    reads both at its next tick: the Stop's doorbell first, then the move from its pipe. The
    move must end stopped and the table stay where it was, held. (The hold is well within the
    loop's hang limit; a trial the watchdog cut short anyway is made again, never judged.)"""
    with server.client() as client:
        move_and_settle(client, target_um=120.0)
        for _ in range(5):
            before = client.get("/diagnostics").json()["loop_restarts"]
            pid = _loop_pid(client)
            os.kill(pid, signal.SIGSTOP)
            try:
                moving = move(client, target_um=400.0)
                assert client.post("/stop").status_code == 202
            finally:
                os.kill(pid, signal.SIGCONT)
            record = wait_for_move_end(client, moving)
            if client.get("/diagnostics").json()["loop_restarts"] == before:
                break
            assert client.post("/reset").status_code == 202  # replaced: try again
            move_and_settle(client, target_um=120.0)
        else:
            raise AssertionError("the loop was replaced in every trial")
        assert record["status"] == "stopped", record
        state = wait_for_state(client, lambda s: s["mode"] in ("holding", "idle"), 3.0, "at rest")
        assert abs(state["position_um"] - 120.0) < 0.5, state  # the move never ran
        # Had it started, a 280 um move would be well under way 0.3 s of stage time later.
        later = wait_for_state(
            client, lambda s: s["time_s"] > state["time_s"] + 0.3, 5.0, "0.3 s later"
        )
        assert abs(later["position_um"] - 120.0) < 0.5, later


def wait_for_move_end(client: httpx.Client, move_id: str) -> dict[str, Any]:
    deadline = time.monotonic() + 10.0
    while True:
        record: dict[str, Any] = client.get(f"/moves/{move_id}").json()
        if record["status"] not in ("queued", "moving"):
            return record
        assert time.monotonic() < deadline, record
        time.sleep(0.01)


def test_the_loop_is_the_only_thread_at_real_time_priority_in_its_process(
    server: Server,
) -> None:
    """A thread pool started after the loop took SCHED_FIFO inherits it: the simulator's BLAS
    pool did, and two consoles starting at once on this 2-core machine each spun at real-time
    priority waiting for a pool worker that could never run, for minutes."""
    with server.client() as client:
        move_and_settle(client, target_um=50.0)
        pid = _loop_pid(client)
    fifo = [
        int(tid)
        for tid in os.listdir(f"/proc/{pid}/task")
        if os.sched_getscheduler(int(tid)) == os.SCHED_FIFO
    ]
    assert fifo == [pid], f"threads at SCHED_FIFO in the loop process {pid}: {fifo}"
