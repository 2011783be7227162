"""The driver against the emulator process over loopback TCP and a pty pair: round trips,
CRC rejection, bounded retries without double steps, a lost link, the board's watchdog."""

from __future__ import annotations

import socket
import threading
import time
import zlib
from collections.abc import Callable

import numpy as np
import pytest

from backend.hardware import protocol as pr
from backend.hardware.board import Board
from backend.hardware.device import DeviceStage
from backend.hardware.stage import DrivePlan, StageFault
from backend.hardware.transport import (
    TCP_HORIZON_TICKS,
    TCP_HORIZON_TICKS_UNPRIORITISED,
    DeviceError,
    transport_for,
)
from sim import StageParams
from tests.device.conftest import Console, Emulator, drive

pytestmark = pytest.mark.timeout(60)


def test_lockstep_round_trips_advance_the_board_by_exactly_each_interval(
    start_emulator: Callable[..., Emulator], link: str
) -> None:
    emulator = start_emulator("--lockstep", "--serial")
    stage = DeviceStage(transport_for(emulator.url(link)))
    try:
        assert not stage.realtime and stage.horizon_ticks == 1
        reading = drive(stage, 2.0, 500)
        assert reading.time_s == pytest.approx(0.5, abs=1e-9)
        assert reading.faults == StageFault.NONE
        assert reading.vcm_voltage_v == pytest.approx(2.0, abs=1e-3)
        assert reading.coil_current_a == pytest.approx(2.0 / 3.657, abs=0.01)  # V / R at rest
        stats = stage.link_stats()
        assert stats["missed"] == 0 and stats["retries"] == 0 and stats["crc_errors"] == 0
        assert stats["replies"] == 502 and 0 < stats["rtt_median_ms"] < 50  # 2 at connect
        assert stats["horizon_depths"] == {0: 500}  # each tick played the command sent for it
    finally:
        stage.close()


def test_corrupted_replies_are_rejected_by_crc_counted_and_resent_without_a_double_step(
    start_emulator: Callable[..., Emulator], link: str
) -> None:
    emulator = start_emulator("--lockstep", "--serial", "--fault", "corrupt_frames=4")
    stage = DeviceStage(transport_for(emulator.url(link)), reply_timeout_s=0.05)
    try:
        reading = drive(stage, 0.0, 200)
        stats = stage.link_stats()
        assert stats["crc_errors"] >= 45  # every 4th reply
        # Every reply refused was resent for, and every exchange missed. On a busy machine a
        # resend's reply can be late too and is resent again (68 retries for 67 exchanges
        # missed, with the two CPU hogs of scripts/repeat.sh beside two workers), and a reply
        # so shifted that the corrupted one answers a resend is no new exchange missed: the
        # three are equal only on an idle machine.
        assert stats["retries"] >= max(stats["missed"], stats["crc_errors"])
        assert reading.time_s == pytest.approx(0.2, abs=1e-9)  # the repeats did not step
        assert reading.faults == StageFault.NONE
    finally:
        stage.close()
    assert "repeats" in emulator.stop()


def test_dropped_replies_are_retried_and_counted_as_missed(
    start_emulator: Callable[..., Emulator],
) -> None:
    emulator = start_emulator("--lockstep", "--fault", "drop_frames=10")
    stage = DeviceStage(transport_for(emulator.tcp_url), reply_timeout_s=0.02)
    try:
        reading = drive(stage, 0.0, 100)
        stats = stage.link_stats()
        assert stats["missed"] >= 9 and stats["retries"] == stats["missed"]
        assert reading.time_s == pytest.approx(0.1, abs=1e-9)
    finally:
        stage.close()


@pytest.mark.parametrize("fault", ["drop_frames", "delay_frames=500"])
def test_a_silent_board_is_a_communication_fault_with_its_reason(
    start_emulator: Callable[..., Emulator], fault: str
) -> None:
    emulator = start_emulator("--lockstep")
    stage = DeviceStage(transport_for(emulator.tcp_url), reply_timeout_s=0.05, tries=3)
    try:
        assert drive(stage, 0.0, 1).faults == StageFault.NONE
        stage.inject(fault.split("=", maxsplit=1)[0], float(fault.partition("=")[2] or 0))
        reading = drive(stage, 1.0, 1)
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
) -> tuple[pr.BoardState, float]:
    """A request and its reply: the board's state and the VCM output of its newest reading."""
    sock.sendall(pr.encode(kind, seq, body))
    while True:
        frame = dec.next()
        if frame is not None:
            assert frame.seq == seq and frame.msg_type == kind | pr.REPLY
            state, n = pr.parse_state(frame.payload)
            offset = pr.STATE_HEAD.size + (n - 1) * pr.READING.size
            vcm_v = pr.READING.unpack_from(frame.payload, offset)[2] if n else float("nan")
            return state, vcm_v
        dec.feed(sock.recv(65536))


def _exchange(
    sock: socket.socket, dec: pr.StreamDecoder, seq: int, volts: float, have: int = -1
) -> tuple[pr.BoardState, float]:
    """One lockstep EXCHANGE playing one tick at `volts`."""
    enc = pr.ExchangeEncoder()
    plan = np.full(1, volts)
    frame = bytes(enc.pack(seq, have, 1, max(have, 0), plan, 1, 0, 0, 0.0, 0.0))
    return _ask_raw(sock, dec, frame, pr.MsgType.EXCHANGE, seq)


def _ask_raw(
    sock: socket.socket, dec: pr.StreamDecoder, frame: bytes, kind: int, seq: int
) -> tuple[pr.BoardState, float]:
    sock.sendall(frame)
    while True:
        reply = dec.next()
        if reply is not None:
            assert reply.seq == seq and reply.msg_type == kind | pr.REPLY, reply
            state, n = pr.parse_state(reply.payload)
            offset = pr.STATE_HEAD.size + (n - 1) * pr.READING.size
            return state, pr.READING.unpack_from(reply.payload, offset)[2]
        dec.feed(sock.recv(65536))


def test_the_board_zeroes_its_drives_when_heartbeats_stop(
    start_emulator: Callable[..., Emulator],
) -> None:
    emulator = start_emulator("--lockstep", "--watchdog-ms", "200")
    sock, dec = _raw(emulator.port)
    with sock:
        state, vcm = _exchange(sock, dec, 1, 3.0)
        state, vcm = _exchange(sock, dec, 2, 3.0, state.tick)
        assert vcm == pytest.approx(3.0, abs=1e-3) and state.status == 0
        silent_since = time.monotonic()
        seq = 3
        while True:  # READ_STATUS is not a heartbeat: it watches without feeding the watchdog
            state, vcm = _ask(sock, dec, pr.MsgType.READ_STATUS, seq)
            seq += 1
            if state.status & StageFault.COMMUNICATION:
                break
            assert time.monotonic() - silent_since < 5.0, "drives still on"
            time.sleep(0.01)
        assert time.monotonic() - silent_since >= 0.2
        # Latched: the plans that come are ignored (drives stay at zero) until it is cleared.
        state, vcm = _exchange(sock, dec, seq, 3.0, state.tick)
        assert vcm == 0.0
        clear = pr.CONTROL_REQ.pack(pr.ControlOp.CLEAR_LATCHED, 0, 0.0)
        assert _ask(sock, dec, pr.MsgType.CONTROL, seq + 1, clear)[0].status == 0
        state, vcm = _exchange(sock, dec, seq + 2, 3.0, state.tick)
        state, vcm = _exchange(sock, dec, seq + 3, 3.0, state.tick)
        assert vcm == pytest.approx(3.0, abs=1e-3)


def test_an_old_console_is_told_the_versions_and_a_new_one_names_an_old_board(
    start_emulator: Callable[..., Emulator],
) -> None:
    """A frame of wire protocol version 1 gets an ERROR reply saying which versions; a v2
    console facing a board that speaks only version 1 refuses to start, saying so."""
    emulator = start_emulator("--lockstep")
    sock, dec = _raw(emulator.port)
    with sock:
        old = bytearray(pr.encode(pr.MsgType.READ_STATUS, 77))
        old[2] = 1
        old[-4:] = pr.CRC.pack(zlib.crc32(bytes(old[:-4])))
        sock.sendall(bytes(old))
        while (frame := dec.next()) is None:
            dec.feed(sock.recv(4096))
        assert frame.msg_type == pr.MsgType.ERROR | pr.REPLY and frame.seq == 77
        assert b"version 1 is not supported" in frame.payload
        assert b"speaks version 2" in frame.payload

    # A board of version 1: it answers only frames of its own version, in its own version.
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def old_board() -> None:
        listener.settimeout(10.0)
        while True:
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            with conn:
                conn.settimeout(2.0)
                try:
                    data = conn.recv(4096)
                except OSError:
                    continue
                if data[:2] == pr.MAGIC.to_bytes(2, "little") and data[2] == 1:
                    reply = bytearray(pr.encode(pr.MsgType.READ_STATUS | pr.REPLY, 0))
                    reply[2] = 1
                    reply[-4:] = pr.CRC.pack(zlib.crc32(bytes(reply[:-4])))
                    conn.sendall(bytes(reply))
                    return

    thread = threading.Thread(target=old_board, daemon=True)
    thread.start()
    with listener, pytest.raises(DeviceError, match="version 1") as caught:
        DeviceStage(transport_for(f"tcp://127.0.0.1:{port}"), reply_timeout_s=0.05)
    assert "this console speaks version 2" in str(caught.value)
    thread.join(5.0)


@pytest.mark.solo
def test_a_realtime_board_keeps_its_own_clock_and_sends_every_reading_it_took(
    start_emulator: Callable[..., Emulator],
) -> None:
    emulator = start_emulator("--realtime")
    stage = DeviceStage(transport_for(emulator.tcp_url))
    try:
        assert stage.realtime and stage.horizon_ticks == TCP_HORIZON_TICKS  # the TCP default
        plan = DrivePlan()
        stage.send(plan)
        stage.advance()
        n = stage.collect()
        start_board, start_wall = stage.readings[n - 1].time_s, time.monotonic()
        times: list[float] = []
        for _ in range(30):  # exchanges 10 ms apart: ten readings each, none lost
            time.sleep(0.01)
            plan.zero(stage.horizon_ticks)
            stage.send(plan)
            stage.advance()
            times += [stage.readings[i].time_s for i in range(stage.collect())]
        wall = time.monotonic() - start_wall
        ticks = np.round(np.diff([start_board, *times]) * 1e3)
        assert set(ticks.tolist()) == {1.0}  # every tick's reading, each once, in order
        board = times[-1] - start_board
        assert 0.5 * wall <= board <= wall + 0.05  # the board's time followed the wall clock
        assert stage.readings[0].faults == StageFault.NONE
    finally:
        stage.close()


def test_a_console_that_vanishes_mid_conversation_leaves_the_board_serving(
    start_emulator: Callable[..., Emulator],
) -> None:
    """A connection reset while the board still has replies for it (a console killed between
    request and reply) ends that connection only: the board goes on serving the next one."""
    emulator = start_emulator("--lockstep")
    linger = (1).to_bytes(4, "little") + (0).to_bytes(4, "little")  # close with a reset
    for attempt in range(30):
        sock, _ = _raw(emulator.port)
        burst = b"".join(pr.encode(pr.MsgType.READ_STATUS, attempt * 1000 + i) for i in range(200))
        sock.sendall(burst)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, linger)
        sock.close()
    assert emulator.proc.poll() is None, emulator.stop()
    sock, dec = _raw(emulator.port)
    with sock:
        state, _ = _ask(sock, dec, pr.MsgType.READ_STATUS, 1)
        assert state.status == 0


@pytest.mark.solo
def test_a_console_without_real_time_priority_plans_further_ahead(
    start_emulator: Callable[..., Emulator], console: Callable[..., Console]
) -> None:
    """A loop that did not get SCHED_FIFO (not asked here, as a user's process or a container
    is refused it) pauses for longer on a busy host: it sends 100 ms of commands ahead, not
    50, and still settles its moves."""
    url = start_emulator("--realtime").tcp_url
    plain = console(url, rt_priority=None)
    ready = plain.axis.ready
    assert ready is not None and ready.realtime["policy"] == "SCHED_OTHER"
    assert ready.horizon_ticks == TCP_HORIZON_TICKS_UNPRIORITISED == 2 * TCP_HORIZON_TICKS
    assert "normal priority" in ready.realtime_text
    record = plain.settle(200e-6)
    assert record.status == "settled"
    assert plain.link()["horizon_ticks"] == TCP_HORIZON_TICKS_UNPRIORITISED


def test_a_board_the_host_did_not_run_holds_its_clock_instead_of_playing_the_stall() -> None:
    """The emulator woken 30 ms late (its host did not run it) plays the 2 ms it may catch up
    and holds its clock for the rest, counted: the ticks it slept through are not played on the
    plan of before the stall, as if the console had been that late."""
    board = Board(StageParams(), realtime=True)
    t0 = 100.0
    board.poll(t0)
    for k in range(1, 11):  # on time: a tick each millisecond
        board.poll(t0 + k * 1e-3 + 1e-4)
    assert board.tick == 10 and board.counters.clock_holds == 0
    late = t0 + 10.1e-3 + 30e-3
    board.poll(late)
    caught_up = board.tick - 10
    assert 2 <= caught_up <= 3  # the 30 it slept through would have been played before
    assert board.counters.clock_holds == 1
    assert board.counters.clock_held_s == pytest.approx(28e-3, abs=1.01e-3)
    board.poll(late + 1.5e-3)  # and on time again from there: a tick a millisecond
    assert 1 <= board.tick - 10 - caught_up <= 2 and board.counters.clock_holds == 1
