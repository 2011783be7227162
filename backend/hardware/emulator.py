"""The stage emulator: the simulator served as a controller board over the wire protocol.

It stands in for the real board (DACs, amplifiers, sensor ADC) in a separate process, over real
TCP sockets and, with a pseudo-terminal pair, a real serial line. In lockstep it advances the
physics by exactly the interval each EXCHANGE asks for, so runs are deterministic; in realtime it
runs the physics on the wall clock in 1 ms steps. A heartbeat watchdog on the wall clock zeroes
both drives when the console falls silent and latches the communication fault until cleared.

Faults are injected from the command line (--fault NAME[=VALUE]) or by CONTROL requests.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import struct
import time
import tty
from dataclasses import dataclass, field

import numpy as np

from backend.hardware import protocol as pr
from backend.hardware.protocol import Fault, MsgType
from backend.hardware.sim_stage import SimulatedStage
from backend.hardware.stage import StageFault
from sim import StageParams

TICK_S = 1e-3
MAX_LOCKSTEP_DT_S = 0.1
DEFAULT_WATCHDOG_S = 0.25
DEFAULT_SPIKE_M = 50e-6

# Injected faults the board itself detects and reports, with the status bit each sets.
STATUS_OF = {
    Fault.SENSOR_DROPOUT: StageFault.SENSOR_MISSING,
    Fault.SENSOR_OUT_OF_RANGE: StageFault.SENSOR_OUT_OF_RANGE,
    Fault.PZT_OPEN_CIRCUIT: StageFault.PZT_DRIVER,
    Fault.AMPLIFIER_OVERLOAD: StageFault.AMPLIFIER_OVERLOAD,
    Fault.OVER_TEMPERATURE: StageFault.OVER_TEMPERATURE,
    Fault.CURRENT_LIMIT: StageFault.CURRENT_LIMIT,
}
# With one of these set the board's amplifiers are off: both drives at zero, commands ignored.
DRIVES_OFF = (
    StageFault.AMPLIFIER_OVERLOAD
    | StageFault.OVER_TEMPERATURE
    | StageFault.CURRENT_LIMIT
    | StageFault.COMMUNICATION
)


def parse_fault(text: str) -> tuple[Fault, float]:
    """'name' or 'name=value' (delay in ms, drop/corrupt probability or every N-th)."""
    name, _, value = text.partition("=")
    fault = pr.FAULT_NAMES.get(name.strip().lower())
    if fault is None:
        raise ValueError(f"unknown fault {name!r}; choose from {', '.join(pr.FAULT_NAMES)}")
    try:
        number = float(value) if value else 0.0
    except ValueError:
        raise ValueError(f"fault {name}: value {value!r} is not a number") from None
    if not math.isfinite(number) or number < 0:
        raise ValueError(f"fault {name}: value must be a finite number >= 0, got {value!r}")
    return fault, number


@dataclass(slots=True)
class BoardCounters:
    frames: int = 0
    exchanges: int = 0
    repeats: int = 0
    bad_frames: int = 0
    dropped: int = 0
    corrupted: int = 0
    watchdog_trips: int = 0


@dataclass
class Board:
    """The board's logic, free of I/O: frames in, reply frames out."""

    params: StageParams
    seed: int = 0
    realtime: bool = False
    watchdog_s: float = DEFAULT_WATCHDOG_S
    counters: BoardCounters = field(default_factory=BoardCounters)

    def __post_init__(self) -> None:
        self.stage = SimulatedStage(self.params, seed=self.seed)
        self.injected: dict[Fault, float] = {}
        self.latched = StageFault.NONE
        self._rng = np.random.default_rng(self.seed + 1)
        self._heard_wall: float | None = None  # the watchdog is armed by the first heartbeat
        self._frame_count = 0
        self._link_counts: dict[Fault, int] = {}
        self._next_tick: float | None = None

    # --- faults ------------------------------------------------------------------------------
    def inject(self, fault: Fault, value: float = 0.0) -> None:
        self.injected[fault] = value
        if fault in STATUS_OF and fault not in (Fault.SENSOR_DROPOUT, Fault.SENSOR_OUT_OF_RANGE):
            self.stage.set_vcm_voltage(0.0)
        if fault is Fault.PZT_OPEN_CIRCUIT:
            self.stage.inject("pzt_open_circuit")
        if fault is Fault.FRICTION_X3:
            self.stage.scale_friction(3.0)

    def clear_injected(self) -> None:
        self.injected.clear()
        self.stage.clear_faults()
        self.stage.scale_friction(1.0)

    def status(self) -> StageFault:
        bits = self.latched
        for fault, bit in STATUS_OF.items():
            if fault in self.injected:
                bits |= bit
        return bits

    def link_fault(self, fault: Fault) -> bool:
        """Whether the next data reply suffers this link fault (drop or corrupt)."""
        if fault not in self.injected:
            return False
        value = self.injected[fault]
        if value >= 1.0:
            self._link_counts[fault] = count = self._link_counts.get(fault, 0) + 1
            return count % round(value) == 0
        return value == 0.0 or bool(self._rng.random() < value)

    def reply_delay_s(self) -> float:
        return self.injected.get(Fault.DELAY_FRAMES, 0.0) * 1e-3

    # --- time --------------------------------------------------------------------------------
    def poll(self, now: float) -> None:
        """Wall-clock duties: the watchdog, and the physics in realtime mode."""
        if self._heard_wall is not None and now - self._heard_wall > self.watchdog_s:
            self.stage.set_vcm_voltage(0.0)
            self.latched |= StageFault.COMMUNICATION
            self._heard_wall = None
            self.counters.watchdog_trips += 1
        if self.realtime:
            if self._next_tick is None:
                self._next_tick = now
            steps = 0
            while self._next_tick <= now and steps < 100:
                self.stage.advance(TICK_S)
                self._next_tick += TICK_S
                steps += 1
            if self._next_tick <= now:  # too far behind: drop the backlog, not the clock
                self._next_tick = now + TICK_S

    def next_deadline(self, now: float) -> float:
        deadline = now + 0.01
        if self._heard_wall is not None:
            deadline = min(deadline, self._heard_wall + self.watchdog_s)
        if self.realtime and self._next_tick is not None:
            deadline = min(deadline, self._next_tick)
        return deadline

    # --- frames ------------------------------------------------------------------------------
    def state(self) -> pr.BoardState:
        reading = self.stage.read()
        status = self.status() | reading.faults
        position = reading.position_m
        if Fault.SENSOR_DROPOUT in self.injected:
            position = math.nan
        elif Fault.NOISE_BURST in self.injected:
            spike = self.injected[Fault.NOISE_BURST] or DEFAULT_SPIKE_M
            sign = 1.0 if self._rng.random() < 0.5 else -1.0
            position += sign * spike * (1.0 + float(self._rng.random()))
        flags = pr.FLAG_REALTIME if self.realtime else 0
        if self.stage.pulse_active:
            flags |= pr.FLAG_PULSE_ACTIVE
        return pr.BoardState(
            self.stage.time_s,
            position,
            reading.coil_current_a,
            int(status),
            self.stage.vcm_voltage_v,
            self.stage.pzt_voltage_v,
            flags,
        )

    def handle(self, frame: pr.Frame, now: float) -> bytes:
        """Act on one request (already CRC-checked) and return its reply frame."""
        self.counters.frames += 1
        self._frame_count += 1
        kind = frame.msg_type
        if kind in (MsgType.EXCHANGE, MsgType.HEARTBEAT, MsgType.SET_VCM, MsgType.FIRE_PZT):
            self._heard_wall = now
        try:
            self._act(kind, frame.payload)
        except (ValueError, pr.ProtocolError) as exc:
            return pr.encode(MsgType.ERROR | pr.REPLY, frame.seq, str(exc).encode()[:200])
        return pr.encode(kind | pr.REPLY, frame.seq, pr.state_payload(self.state()))

    def _act(self, kind: int, payload: bytes) -> None:
        off = bool(self.status() & DRIVES_OFF)
        stage = self.stage
        if kind == MsgType.EXCHANGE:
            vcm, amplitude, width, dt = _unpack(pr.EXCHANGE_REQ, payload)
            self.counters.exchanges += 1
            self._drive(vcm, amplitude, width, off)
            if not self.realtime and dt > 0.0:
                if dt > MAX_LOCKSTEP_DT_S:
                    raise ValueError(f"dt_s {dt:g} exceeds {MAX_LOCKSTEP_DT_S:g} s")
                stage.advance(dt)
        elif kind == MsgType.SET_VCM:
            (vcm,) = _unpack(pr.SET_VCM_REQ, payload)
            self._drive(vcm, 0.0, 0.0, off)
        elif kind == MsgType.FIRE_PZT:
            amplitude, width = _unpack(pr.FIRE_PZT_REQ, payload)
            self._drive(stage.vcm_voltage_v, amplitude, width, off)
        elif kind == MsgType.CONTROL:
            op, code, value = pr.CONTROL_REQ.unpack(_check_size(pr.CONTROL_REQ, payload))
            if op == pr.ControlOp.INJECT:
                try:
                    fault = Fault(code)
                except ValueError:
                    raise ValueError(f"unknown fault code {code}") from None
                self.inject(fault, value)
            elif op == pr.ControlOp.CLEAR_INJECTED:
                self.clear_injected()
            elif op == pr.ControlOp.CLEAR_LATCHED:
                self.latched = StageFault.NONE
            else:
                raise ValueError(f"unknown control op {op}")
        elif kind not in (MsgType.HEARTBEAT, MsgType.READ_SENSOR, MsgType.READ_STATUS):
            raise ValueError(f"unknown message type 0x{kind:02x}")

    def _drive(self, vcm: float, amplitude: float, width: float, off: bool) -> None:
        if not (math.isfinite(vcm) and math.isfinite(amplitude) and math.isfinite(width)):
            raise ValueError("drive values must be finite")
        stage = self.stage
        stage.set_vcm_voltage(0.0 if off else vcm)
        if amplitude > 0.0 and not off and not stage.pulse_active:
            stage.fire_pzt_pulse(amplitude, width)


def _check_size(layout: struct.Struct, payload: bytes) -> bytes:
    if len(payload) != layout.size:
        raise pr.ProtocolError("payload", f"payload of {len(payload)} bytes, not {layout.size}")
    return payload


def _unpack(layout: struct.Struct, payload: bytes) -> tuple[float, ...]:
    return tuple(layout.unpack(_check_size(layout, payload)))


class _Peer:
    """One connection (a TCP client or the pty master): its decoder and its last reply."""

    def __init__(self, fd: int, sock: socket.socket | None) -> None:
        self.fd = fd
        self.sock = sock
        self.decoder = pr.StreamDecoder()
        self.last: tuple[int, int, bytes] | None = None  # (type, seq, reply) for repeats

    def send(self, data: bytes) -> None:
        try:
            if self.sock is not None:
                self.sock.sendall(data)
            else:
                os.write(self.fd, data)
        except BlockingIOError:
            pass  # nobody reads the serial line: the frame is lost, as on a wire


class EmulatorServer:
    """Serves a Board over TCP (every connected client) and optionally a pty (serial line)."""

    def __init__(
        self, board: Board, host: str = "127.0.0.1", port: int = 0, serial: bool = False
    ) -> None:
        self.board = board
        self.listener = socket.create_server((host, port))
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.url = f"tcp://{host}:{self.port}"
        self.serial_path: str | None = None
        self._peers: dict[int, _Peer] = {}
        self._pending: list[tuple[float, _Peer, bytes]] = []  # delayed replies
        self._slave_fd: int | None = None
        if serial:
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._slave_fd = slave  # held open so the line survives the console reopening it
            self.serial_path = os.ttyname(slave)
            self._peers[master] = _Peer(master, None)
        self.running = True

    def serve_forever(self) -> None:
        board = self.board
        try:
            while self.running:
                now = time.monotonic()
                board.poll(now)
                deadline = board.next_deadline(now)
                if self._pending:
                    deadline = min(deadline, *(p[0] for p in self._pending))
                fds = [self.listener.fileno(), *self._peers]
                ready, _, _ = select.select(fds, [], [], max(0.0, deadline - time.monotonic()))
                for fd in ready:
                    if fd == self.listener.fileno():
                        self._accept()
                    else:
                        self._receive(self._peers[fd])
                self._flush_pending(time.monotonic())
        finally:
            self.close()

    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except BlockingIOError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._peers[sock.fileno()] = _Peer(sock.fileno(), sock)

    def _drop_peer(self, peer: _Peer) -> None:
        del self._peers[peer.fd]
        self._pending = [p for p in self._pending if p[1] is not peer]
        if peer.sock is not None:
            peer.sock.close()

    def _receive(self, peer: _Peer) -> None:
        try:
            data = peer.sock.recv(65536) if peer.sock is not None else os.read(peer.fd, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            if peer.sock is not None:
                self._drop_peer(peer)
            return
        peer.decoder.feed(data)
        board = self.board
        while True:
            try:
                frame = peer.decoder.next()
            except pr.ProtocolError:
                board.counters.bad_frames += 1
                continue
            if frame is None:
                return
            self._answer(peer, frame)

    def _answer(self, peer: _Peer, frame: pr.Frame) -> None:
        board = self.board
        now = time.monotonic()
        if peer.last is not None and peer.last[:2] == (frame.msg_type, frame.seq):
            board.counters.repeats += 1  # a resend: the same reply, no second step
            reply = peer.last[2]
            if frame.msg_type in (MsgType.EXCHANGE, MsgType.HEARTBEAT):
                board._heard_wall = now
        else:
            reply = board.handle(frame, now)
            peer.last = (frame.msg_type, frame.seq, reply)
        if frame.msg_type != MsgType.CONTROL:  # control always gets through, to clear faults
            if board.link_fault(Fault.DROP_FRAMES):
                board.counters.dropped += 1
                return
            if board.link_fault(Fault.CORRUPT_FRAMES):
                board.counters.corrupted += 1
                damaged = bytearray(reply)
                damaged[pr.HEADER_SIZE] ^= 0xFF
                reply = bytes(damaged)
        delay = board.reply_delay_s() if frame.msg_type != MsgType.CONTROL else 0.0
        if delay > 0.0:
            self._pending.append((now + delay, peer, reply))
        else:
            peer.send(reply)

    def _flush_pending(self, now: float) -> None:
        if not self._pending:
            return
        due = [p for p in self._pending if p[0] <= now]
        self._pending = [p for p in self._pending if p[0] > now]
        for _, peer, reply in due:
            if peer.fd in self._peers:
                peer.send(reply)

    def close(self) -> None:
        for peer in list(self._peers.values()):
            if peer.sock is not None:
                peer.sock.close()
            else:
                with contextlib.suppress(OSError):
                    os.close(peer.fd)
        self._peers.clear()
        if self._slave_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._slave_fd)
            self._slave_fd = None
        self.listener.close()


def run(
    params: StageParams,
    host: str,
    port: int,
    realtime: bool,
    serial: bool,
    faults: list[tuple[Fault, float]],
    watchdog_s: float,
    seed: int,
) -> int:
    """The `piezo-console emulator` process: serve until SIGTERM or SIGINT."""
    import signal

    board = Board(params, seed=seed, realtime=realtime, watchdog_s=watchdog_s)
    for fault, value in faults:
        board.inject(fault, value)
    server = EmulatorServer(board, host, port, serial)

    def stop(*_: object) -> None:
        server.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    where = server.url + (f" serial://{server.serial_path}" if server.serial_path else "")
    mode = "realtime" if realtime else "lockstep"
    print(f"piezo-console emulator: ready on {where} ({mode})", flush=True)
    server.serve_forever()
    c = board.counters
    print(
        f"piezo-console emulator: stopped after {c.frames} frames ({c.exchanges} exchanges, "
        f"{c.repeats} repeats, {c.bad_frames} bad, {c.watchdog_trips} watchdog trips)",
        flush=True,
    )
    return 0
