"""Each fault injected on the emulator ends, within one tick of the console seeing it, in fault
mode with both drives at zero and the reason named; the console reconnects after a restart."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from backend.records import Mode
from tests.device.conftest import Console, Emulator, wait_for

pytestmark = pytest.mark.timeout(90)


def _assert_safe_within_one_tick(console: Console, since: int, words: str) -> None:
    wait_for(lambda: console.mode == "fault", 10, "in fault")
    wait_for(lambda: console.ring.next_seq > since + 5, 5, "ticking")
    _, after = console.first_fault_tick(since)
    # The tick after the fault was seen: the board reports both drives at zero.
    assert after["vcm_voltage_v"] == 0.0 and after["pzt_voltage_v"] == 0.0
    fault = console.state.fault or ""
    assert words in fault.lower(), fault


@pytest.mark.parametrize(
    ("fault", "words"),
    [
        ("sensor_dropout", "sensor missing"),
        ("amplifier_overload", "amplifier overload"),
        ("pzt_open_circuit", "pzt driver"),
        ("noise_burst", "sensor implausible"),
        ("over_temperature", "over temperature"),
        ("current_limit", "current limit"),
    ],
)
def test_a_board_fault_stops_a_hold_safely_and_names_itself(
    start_emulator: Callable[..., Emulator],
    console: Callable[..., Console],
    fault: str,
    words: str,
) -> None:
    c = console(start_emulator("--lockstep").tcp_url)
    c.settle(150e-6)
    assert c.state.vcm_voltage_v != 0.0  # holding against the preload
    since = c.ring.next_seq
    c.axis.inject(fault)
    _assert_safe_within_one_tick(c, since, words)
    # Reset with the fault still there: refused, saying why. Cleared and reset: control again.
    answer = c.axis.reset()
    if fault != "noise_burst":  # the board cannot flag a noise burst: it has nothing to report
        assert not answer.ok and "still reports" in (answer.reason or ""), answer
        assert c.mode == "fault"
    c.axis.clear_faults()
    wait_for(lambda: c.ring.next_seq > since + 50, 5, "ticking")
    if c.mode == "fault":
        assert c.axis.reset().ok
    wait_for(lambda: c.mode == "idle", 5, "idle after reset")
    c.settle(100e-6)


def test_a_lost_link_faults_with_its_reason_and_drives_zero_over_serial(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    emulator = start_emulator("--lockstep", "--serial")
    c = console(emulator.url("serial"))
    c.settle(150e-6)
    since = c.ring.next_seq
    c.axis.inject("drop_frames")
    wait_for(lambda: c.mode == "fault", 10, "in fault")
    state = c.state
    assert f"communication lost with {emulator.serial_url}: no reply in 3 tries" in (
        state.fault or ""
    )
    assert state.position_m != state.position_m  # NaN, not stale
    wait_for(lambda: c.ring.next_seq > since + 5, 5, "ticking")
    assert c.link()["links_lost"] >= 1


def test_a_stuck_table_ends_a_move_in_fault_with_the_drives_at_zero(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    """Friction x3: the table does not follow (the breakaway thrust reaches twice the expected
    static friction, or the reference runs away from a table at rest), and the console faults
    on it long before the move's timeout, drives at zero, saying the table is stuck."""
    c = console(start_emulator("--lockstep", "--fault", "friction_x3").tcp_url)
    started = c.state.time_s
    record = c.move(300e-6)
    wait_for(lambda: c.mode == "fault", 30, "in fault")
    wait_for(lambda: record.finished, 2, "the move ended")
    assert record.status == "failed"
    wait_for(lambda: c.state.vcm_voltage_v == 0.0, 1, "drive at zero")
    state = c.state
    assert (state.fault or "").startswith("table stuck: no motion"), state.fault
    assert state.time_s - started < 1.0, "detected only after a second of stage time"


def test_the_console_reconnects_when_the_emulator_restarts(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    first = start_emulator("--lockstep")
    c = console(first.tcp_url)
    c.settle(120e-6)
    first.stop(signal.SIGKILL)
    wait_for(lambda: c.mode == "fault", 10, "in fault")
    assert f"communication lost with {first.tcp_url}" in (c.state.fault or "")
    start_emulator("--lockstep", port=first.port)
    wait_for(lambda: (c.axis.link or {}).get("reconnects", 0) >= 1, 20, "reconnected")
    # Latched: the link is back, the fault stays until the operator resets.
    back = c.ring.next_seq
    wait_for(lambda: c.ring.next_seq > back + 50, 5, "ticking on the new link")
    assert c.mode == "fault"
    assert c.axis.reset().ok
    wait_for(lambda: c.mode == "idle", 5, "idle after reset")
    c.settle(50e-6)


@pytest.mark.solo
def test_a_realtime_board_whose_replies_always_come_late_faults_before_the_loop_runs_away(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    """Every reply 10 ms late: the loop is closed ten ticks too late to be stable. The console
    sees the board playing stale predictions most of the time and faults, drives at zero,
    saying so, before the table could run away."""
    c = console(start_emulator("--realtime", "--fault", "delay_frames=10").tcp_url)
    assert c.axis.ready is not None and c.axis.ready.board_realtime
    record = c.move(300e-6)
    wait_for(lambda: c.mode == "fault", 20, "in fault")
    wait_for(lambda: record.finished, 2, "the move ended")
    fault = c.state.fault or ""
    assert "too slow for a board on its own clock" in fault, fault
    wait_for(lambda: c.state.vcm_voltage_v == 0.0, 2, "drive at zero")
    _, cols = c.ring.read(record.start_seq)
    moving = cols["mode"] != Mode.FAULT.code
    assert np.nanmax(cols["position_um"]) < 320.0  # no runaway past the target
    assert cols["t_s"][moving][-1] - cols["t_s"][0] < 0.5  # caught within half a second


@pytest.mark.solo
def test_a_realtime_board_plays_the_plan_through_a_late_host_and_the_moves_settle(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    """The console's loop process frozen for 30 ms every 150 ms (SIGSTOP, SIGCONT: a host
    late by 30 ticks): the board plays the predicted commands meanwhile, the console takes
    the readings it missed, and the moves settle to 10 nm with no fault (before the horizon,
    the console faulted "fell behind the stage" at 3 ms)."""
    c = console(start_emulator("--realtime").tcp_url)
    pid = c.axis.loop.pid
    assert pid is not None
    done = threading.Event()

    def freeze() -> None:
        while not done.wait(0.15):
            os.kill(pid, signal.SIGSTOP)
            time.sleep(0.03)
            os.kill(pid, signal.SIGCONT)

    freezer = threading.Thread(target=freeze, daemon=True)
    freezer.start()
    try:
        for target_m in (300e-6, 120e-6, 121.23e-6):
            record = c.settle(target_m)
            assert record.status == "settled"
    finally:
        done.set()
        freezer.join(2.0)
    state = c.state
    assert state.mode == "holding" and abs(state.target_m - state.position_m) <= 10e-9
    assert state.max_batch >= 25  # an exchange brought the readings of the frozen ticks
    depths = c.link()["horizon_depths"]
    assert max(depths) >= 25, depths  # the board played predictions that far ahead
    assert c.axis.loop.restarts == 0  # 30 ms is not a hang


@pytest.mark.solo
def test_a_host_that_stops_the_board_and_the_console_together_faults_no_move(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    """A virtual machine whose vCPUs are taken away (steal) stops the emulated board and the
    console together: here both frozen 15 ms in every 25. The board does not play the ticks it
    slept through on the old plan (a real board never sleeps), it holds its clock and says so,
    and every move settles. Before, 4 of these 5 moves failed: "commands reach the board too
    late: ... predictions over 8 ticks old" (the fault CI hosts showed)."""
    emulator = start_emulator("--realtime")
    c = console(emulator.tcp_url)
    pids = [c.axis.loop.pid, emulator.proc.pid]
    assert None not in pids
    done = threading.Event()

    def steal() -> None:
        with contextlib.suppress(PermissionError):  # exact stalls where the host allows
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
        while not done.wait(0.010):
            for pid in pids:
                os.kill(pid, signal.SIGSTOP)
            time.sleep(0.015)
            for pid in pids:
                os.kill(pid, signal.SIGCONT)

    stealer = threading.Thread(target=steal, daemon=True)
    stealer.start()
    try:
        for target_m in (300e-6, 120e-6, 121.23e-6, 400e-6, 50e-6):
            c.settle(target_m)
    finally:
        done.set()
        stealer.join(2.0)
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
    assert c.axis.loop.restarts == 0
    said = emulator.stop()
    held = re.search(r"its clock held (\d+) times for (\d+) ms", said)
    assert held is not None and int(held.group(1)) > 0, said[-500:]
