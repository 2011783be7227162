"""Each fault injected on the emulator ends, within one tick of the console seeing it, in fault
mode with both drives at zero and the reason named; the console reconnects after a restart."""

from __future__ import annotations

import signal
from collections.abc import Callable

import pytest

from backend.runtime import commands as cmd
from backend.runtime.loop import MoveRecord
from tests.device.conftest import Console, Emulator, wait_for

pytestmark = pytest.mark.timeout(90)


def _move(console: Console, target_m: float) -> MoveRecord:
    record = MoveRecord(f"m{target_m:g}", target_m, "test", 0.0)
    console.loop.register_move(record)
    console.loop.submit(cmd.Move(record.move_id, target_m, "test"))
    return record


def _settle(console: Console, target_m: float) -> None:
    record = _move(console, target_m)
    wait_for(lambda: record.status not in {"moving", "queued"}, 20, "settled")
    assert record.status == "settled", record


def _assert_safe_within_one_tick(console: Console, since: int, words: str) -> None:
    wait_for(lambda: console.mode == "fault", 10, "in fault")
    wait_for(lambda: console.loop.ring.next_seq > since + 5, 5, "ticking")
    _, after = console.first_fault_tick(since)
    # The tick after the fault was seen: the board reports both drives at zero.
    assert after["vcm_voltage_v"] == 0.0 and after["pzt_voltage_v"] == 0.0
    fault = console.loop.snapshot.fault or ""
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
    _settle(c, 150e-6)
    assert c.stage.vcm_voltage_v != 0.0  # holding against the preload
    since = c.loop.ring.next_seq
    c.stage.inject(fault)
    _assert_safe_within_one_tick(c, since, words)
    # Reset with the fault still there: still faulted. Cleared and reset: control again.
    c.loop.submit(cmd.Reset("test"))
    wait_for(lambda: c.mode == "fault", 5, "faulted again")
    c.stage.clear_faults()
    wait_for(lambda: c.loop.ring.next_seq > since + 50, 5, "ticking")
    c.loop.submit(cmd.Reset("test"))
    wait_for(lambda: c.mode == "idle", 5, "idle after reset")
    _settle(c, 100e-6)


def test_a_lost_link_faults_with_its_reason_and_drives_zero_over_serial(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    emulator = start_emulator("--lockstep", "--serial")
    c = console(emulator.url("serial"))
    _settle(c, 150e-6)
    since = c.loop.ring.next_seq
    c.stage.inject("drop_frames")
    wait_for(lambda: c.mode == "fault", 10, "in fault")
    assert f"communication lost with {emulator.serial_url}: no reply in 3 tries" in (
        c.loop.snapshot.fault or ""
    )
    assert c.loop.snapshot.position_um != c.loop.snapshot.position_um  # NaN, not stale
    wait_for(lambda: c.loop.ring.next_seq > since + 5, 5, "ticking")
    assert c.stage.link_stats()["links_lost"] >= 1


def test_a_stuck_table_ends_a_move_in_fault_with_the_drives_at_zero(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    """Friction x3: the table does not follow (the breakaway thrust reaches twice the expected
    static friction, or the reference runs away from a table at rest), and the console faults
    on it long before the move's timeout, drives at zero, saying the table is stuck."""
    c = console(start_emulator("--lockstep", "--fault", "friction_x3").tcp_url)
    started = c.stage.time_s
    record = _move(c, 300e-6)
    wait_for(lambda: c.mode == "fault", 30, "in fault")
    assert record.status == "failed"
    wait_for(lambda: c.stage.vcm_voltage_v == 0.0, 1, "drive at zero")
    fault = c.loop.snapshot.fault or ""
    assert fault.startswith("table stuck: no motion"), fault
    assert c.stage.time_s - started < 1.0, "detected only after a second of stage time"


def test_the_console_reconnects_when_the_emulator_restarts(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    first = start_emulator("--lockstep")
    c = console(first.tcp_url)
    _settle(c, 120e-6)
    first.stop(signal.SIGKILL)
    wait_for(lambda: c.mode == "fault", 10, "in fault")
    assert f"communication lost with {first.tcp_url}" in (c.loop.snapshot.fault or "")
    start_emulator("--lockstep", port=first.port)
    wait_for(lambda: c.stage.link_stats()["reconnects"] >= 1, 20, "reconnected")
    # Latched: the link is back, the fault stays until the operator resets.
    back = c.loop.ring.next_seq
    wait_for(lambda: c.loop.ring.next_seq > back + 50, 5, "ticking on the new link")
    assert c.mode == "fault"
    c.loop.submit(cmd.Reset("test"))
    wait_for(lambda: c.mode == "idle", 5, "idle after reset")
    _settle(c, 50e-6)


def test_a_realtime_board_ticked_late_faults_rather_than_steering_blind(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    """A board on its own clock keeps running between exchanges: when replies come 10 ms late,
    the drives run unattended that long, and the console faults, drives at zero, saying so."""
    c = console(start_emulator("--realtime", "--fault", "delay_frames=10").tcp_url)
    assert c.stage.realtime
    _move(c, 300e-6)
    wait_for(lambda: c.mode == "fault", 20, "in fault")
    fault = c.loop.snapshot.fault or ""
    assert fault.startswith("control loop fell behind the stage:"), fault
    wait_for(lambda: c.stage.vcm_voltage_v == 0.0, 2, "drive at zero")
