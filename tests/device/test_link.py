"""The driver against the emulator process over loopback TCP and a pty pair: round trips,
CRC rejection, bounded retries without double steps, a lost link, the board's watchdog."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import pytest

from backend.hardware import protocol as pr
from backend.hardware.device import DeviceStage, transport_for
from backend.hardware.stage import StageFault
from tests.device.conftest import Emulator

pytestmark = pytest.mark.timeout(60)


def test_lockstep_round_trips_advance_the_board_by_exactly_each_interval(
    start_emulator: Callable[..., Emulator], link: str
) -> None:
    emulator = start_emulator("--lockstep", "--serial")
    stage = DeviceStage(transport_for(emulator.url(link)))
    try:
        assert not stage.realtime
        stage.set_vcm_voltage(2.0)
        for _ in range(500):
            stage.advance(1e-3)
        reading = stage.read()
        assert reading.time_s == pytest.approx(0.5, abs=1e-9)
        assert reading.faults == StageFault.NONE
        assert stage.vcm_voltage_v == pytest.approx(2.0, abs=1e-3)
        assert reading.coil_current_a == pytest.approx(2.0 / 3.657, abs=0.01)  # V / R at rest
        stats = stage.link_stats()
        assert stats["missed"] == 0 and stats["retries"] == 0 and stats["crc_errors"] == 0
        assert stats["replies"] == 501 and 0 < stats["rtt_median_ms"] < 50
    finally:
        stage.close()


def test_corrupted_replies_are_rejected_by_crc_counted_and_resent_without_a_double_step(
    start_emulator: Callable[..., Emulator], link: str
) -> None:
    emulator = start_emulator("--lockstep", "--serial", "--fault", "corrupt_frames=4")
    stage = DeviceStage(transport_for(emulator.url(link)), reply_timeout_s=0.05)
    try:
        for _ in range(200):
            stage.advance(1e-3)
        stats = stage.link_stats()
        assert stats["crc_errors"] >= 45  # every 4th reply
        assert stats["retries"] == stats["crc_errors"] == stats["missed"]
        assert stage.read().time_s == pytest.approx(0.2, abs=1e-9)  # the repeats did not step
        assert stage.read().faults == StageFault.NONE
    finally:
        stage.close()
    assert "repeats" in emulator.stop()


def test_dropped_replies_are_retried_and_counted_as_missed(
    start_emulator: Callable[..., Emulator],
) -> None:
    emulator = start_emulator("--lockstep", "--fault", "drop_frames=10")
    stage = DeviceStage(transport_for(emulator.tcp_url), reply_timeout_s=0.02)
    try:
        for _ in range(100):
            stage.advance(1e-3)
        stats = stage.link_stats()
        assert stats["missed"] >= 9 and stats["retries"] == stats["missed"]
        assert stage.read().time_s == pytest.approx(0.1, abs=1e-9)
    finally:
        stage.close()


@pytest.mark.parametrize("fault", ["drop_frames", "delay_frames=500"])
def test_a_silent_board_is_a_communication_fault_with_its_reason(
    start_emulator: Callable[..., Emulator], fault: str
) -> None:
    emulator = start_emulator("--lockstep")
    stage = DeviceStage(transport_for(emulator.tcp_url), reply_timeout_s=0.05, tries=3)
    try:
        stage.advance(1e-3)
        assert stage.read().faults == StageFault.NONE
        stage.inject(fault.split("=", maxsplit=1)[0], float(fault.partition("=")[2] or 0))
        stage.set_vcm_voltage(1.0)
        stage.advance(1e-3)
        reading = stage.read()
        assert reading.faults & StageFault.COMMUNICATION
        assert reading.position_m != reading.position_m  # NaN: no stale position
        detail = stage.fault_detail()
        assert detail == f"communication lost with {emulator.tcp_url}: no reply in 3 tries"
    finally:
        stage.close()


def _raw(port: int) -> tuple[socket.socket, pr.StreamDecoder]:
    sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    return sock, pr.StreamDecoder()


def _ask(
    sock: socket.socket, dec: pr.StreamDecoder, kind: int, seq: int, body: bytes = b""
) -> pr.BoardState:
    sock.sendall(pr.encode(kind, seq, body))
    while True:
        frame = dec.next()
        if frame is not None:
            assert frame.seq == seq and frame.msg_type == kind | pr.REPLY
            return pr.parse_state(frame.payload)
        dec.feed(sock.recv(4096))


def test_the_board_zeroes_its_drives_when_heartbeats_stop(
    start_emulator: Callable[..., Emulator],
) -> None:
    emulator = start_emulator("--lockstep", "--watchdog-ms", "200")
    sock, dec = _raw(emulator.port)
    with sock:
        state = _ask(sock, dec, pr.MsgType.SET_VCM, 1, pr.SET_VCM_REQ.pack(3.0))
        assert state.vcm_voltage_v == pytest.approx(3.0, abs=1e-3) and state.status == 0
        silent_since = time.monotonic()
        seq = 2
        while True:  # READ_STATUS is not a heartbeat: it watches without feeding the watchdog
            state = _ask(sock, dec, pr.MsgType.READ_STATUS, seq)
            seq += 1
            if state.vcm_voltage_v == 0.0:
                break
            assert time.monotonic() - silent_since < 5.0, "drives still on"
            time.sleep(0.01)
        assert time.monotonic() - silent_since >= 0.2
        assert state.status & StageFault.COMMUNICATION  # latched
        # Commands are refused (drives stay at zero) until the latch is cleared.
        state = _ask(sock, dec, pr.MsgType.SET_VCM, seq, pr.SET_VCM_REQ.pack(3.0))
        assert state.vcm_voltage_v == 0.0
        clear = pr.CONTROL_REQ.pack(pr.ControlOp.CLEAR_LATCHED, 0, 0.0)
        assert _ask(sock, dec, pr.MsgType.CONTROL, seq + 1, clear).status == 0
        state = _ask(sock, dec, pr.MsgType.SET_VCM, seq + 2, pr.SET_VCM_REQ.pack(3.0))
        assert state.vcm_voltage_v == pytest.approx(3.0, abs=1e-3)


def test_a_realtime_board_keeps_its_own_clock_and_the_driver_waits_for_each_tick(
    start_emulator: Callable[..., Emulator],
) -> None:
    emulator = start_emulator("--realtime")
    stage = DeviceStage(transport_for(emulator.tcp_url))
    try:
        assert stage.realtime
        start_board, start_wall = stage.time_s, time.monotonic()
        for _ in range(300):
            stage.advance(1e-3)
        wall = time.monotonic() - start_wall
        assert wall >= 0.29  # advance() blocked for the ticks
        board = stage.read().time_s - start_board
        assert 0.5 * wall <= board <= wall + 0.05  # the board's time followed the wall clock
        assert stage.read().faults == StageFault.NONE
    finally:
        stage.close()
