"""A real stage: a controller board over the wire protocol (docs/protocol.md), by TCP or serial.

`DeviceStage` implements the same Stage interface as the simulator. One control tick is one
EXCHANGE round trip, made in advance(): the commands the loop set during the tick go out, and the
board's state comes back for the next tick's read(). A reply that does not come within the
timeout is asked for again with the same sequence number (the board answers a repeat without
acting twice); after the last try the link counts as lost, read() reports
StageFault.COMMUNICATION with the reason, and advance() reconnects with backoff. The fault stays
latched after reconnection until the operator's reset.
"""

from __future__ import annotations

import math
import queue
import select
import socket
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlparse

import numpy as np

from backend.hardware import protocol as pr
from backend.hardware.protocol import MsgType
from backend.hardware.stage import Stage, StageFault, StageReading

RTT_HISTORY = 1 << 17
# The console's fault names (as the simulator's) onto the board's injectable faults.
CONSOLE_FAULTS = {
    "sensor_dropout": pr.Fault.SENSOR_DROPOUT,
    "sensor_out_of_range": pr.Fault.SENSOR_OUT_OF_RANGE,
    "amplifier_overload": pr.Fault.AMPLIFIER_OVERLOAD,
    "pzt_open_circuit": pr.Fault.PZT_OPEN_CIRCUIT,
}


class DeviceError(ConnectionError):
    """The board cannot be reached or refused a request."""


class Transport(ABC):
    """A byte stream to the board."""

    url: str

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def write(self, data: bytes | bytearray) -> None: ...

    @abstractmethod
    def read(self, timeout_s: float) -> bytes:
        """What arrived within timeout_s (b"" if nothing); ConnectionError if the link closed."""


class TcpTransport(Transport):
    def __init__(self, host: str, port: int, connect_timeout_s: float = 1.0) -> None:
        self.host, self.port = host, port
        self.url = f"tcp://{host}:{port}"
        self.connect_timeout_s = connect_timeout_s
        self._sock: socket.socket | None = None

    def open(self) -> None:
        self.close()
        sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._sock = sock

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def write(self, data: bytes | bytearray) -> None:
        if self._sock is None:
            raise ConnectionError("not connected")
        self._sock.setblocking(True)
        try:
            self._sock.sendall(data)
        finally:
            self._sock.setblocking(False)

    def read(self, timeout_s: float) -> bytes:
        sock = self._sock
        if sock is None:
            raise ConnectionError("not connected")
        ready, _, _ = select.select([sock], [], [], max(0.0, timeout_s))
        if not ready:
            return b""
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return b""
        if not data:
            raise ConnectionError("the board closed the connection")
        return data


class SerialTransport(Transport):
    """A serial line via pyserial: a device path such as /dev/ttyUSB0 or /dev/pts/3."""

    def __init__(self, path: str, baudrate: int = 2_000_000) -> None:
        self.path = path
        self.url = f"serial://{path}"
        self.baudrate = baudrate
        self._port: Any = None

    def open(self) -> None:
        import serial

        self.close()
        try:
            port = serial.serial_for_url(self.path, baudrate=self.baudrate, timeout=0)
        except serial.SerialException as exc:
            raise ConnectionError(str(exc)) from None
        port.reset_input_buffer()
        self._port = port

    def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None

    def write(self, data: bytes | bytearray) -> None:
        if self._port is None:
            raise ConnectionError("not connected")
        import serial

        try:
            self._port.write(data)
        except serial.SerialException as exc:
            raise ConnectionError(str(exc)) from None

    def read(self, timeout_s: float) -> bytes:
        port = self._port
        if port is None:
            raise ConnectionError("not connected")
        import serial

        try:
            ready, _, _ = select.select([port.fileno()], [], [], max(0.0, timeout_s))
            if not ready:
                return b""
            data: bytes = port.read(max(1, port.in_waiting))
        except (serial.SerialException, OSError) as exc:
            raise ConnectionError(str(exc)) from None
        return data


def transport_for(url: str) -> Transport:
    """tcp://HOST:PORT, serial:///dev/ttyX (or serial://PATH), or a bare /dev path."""
    if url.startswith("/dev/"):
        return SerialTransport(url)
    parsed = urlparse(url)
    if parsed.scheme == "tcp":
        if not parsed.hostname or parsed.port is None:
            raise ValueError(f"{url}: expected tcp://HOST:PORT")
        return TcpTransport(parsed.hostname, parsed.port)
    if parsed.scheme == "serial":
        path = parsed.netloc + parsed.path
        if not path:
            raise ValueError(f"{url}: expected serial:///dev/DEVICE")
        return SerialTransport(path)
    raise ValueError(f"{url}: expected sim, tcp://HOST:PORT or serial:///dev/DEVICE")


@dataclass(slots=True)
class LinkCounters:
    sent: int = 0  # frames written, resends included
    replies: int = 0
    retries: int = 0  # resends after a timeout
    crc_errors: int = 0
    protocol_errors: int = 0  # bad magic, version or length
    stale: int = 0  # replies to an earlier request (arrived after their resend)
    missed: int = 0  # exchanges whose first try got no valid reply in time
    refused: int = 0  # requests the board answered with ERROR
    links_lost: int = 0
    reconnects: int = 0


class DeviceStage(Stage):
    name = "device"

    def __init__(
        self,
        transport: Transport,
        reply_timeout_s: float = 0.1,
        tries: int = 3,
        backoff_s: tuple[float, float] = (0.05, 2.0),
    ) -> None:
        self.transport = transport
        self.url = transport.url
        self.reply_timeout_s = reply_timeout_s
        self.tries = tries
        self.backoff_min_s, self.backoff_max_s = backoff_s
        self.counters = LinkCounters()
        self.rtts_s = np.zeros(RTT_HISTORY)
        self.rtt_count = 0
        self._decoder = pr.StreamDecoder()
        self._encoder = pr.ExchangeEncoder()
        self._seq = 0
        self._vcm_v = 0.0
        self._pulse: tuple[float, float] | None = None
        self._controls: queue.SimpleQueue[tuple[int, int, float]] = queue.SimpleQueue()
        self._link_up = False
        self._latched = StageFault.NONE
        self._detail: str | None = None
        self._retry_at = 0.0
        self._backoff = self.backoff_min_s
        self._state = pr.BoardState(0.0, math.nan, 0.0, 0, 0.0, 0.0, 0)
        self._next_due: float | None = None
        self.last_refusal: str | None = None
        try:
            transport.open()
        except OSError as exc:
            raise DeviceError(f"cannot reach the stage at {self.url}: {exc}") from None
        self._link_up = True
        # A new session starts from rest: acknowledge what a previous session left latched.
        state = self._request(
            MsgType.CONTROL, pr.CONTROL_REQ.pack(pr.ControlOp.CLEAR_LATCHED, 0, 0)
        )
        if state is None:
            transport.close()
            raise DeviceError(self._detail or f"no reply from the stage at {self.url}")
        self._realtime = bool(state.flags & pr.FLAG_REALTIME)

    # --- the Stage interface -----------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self._state.time_s

    @property
    def realtime(self) -> bool:
        return self._realtime

    def read(self) -> StageReading:
        s = self._state
        faults = StageFault(s.status) | self._latched
        if not self._link_up:
            return StageReading(s.time_s, math.nan, math.nan, faults)
        return StageReading(s.time_s, s.position_m, s.coil_current_a, faults)

    def set_vcm_voltage(self, volts: float) -> float:
        if not math.isfinite(volts):
            raise ValueError(f"volts must be finite, got {volts!r}")
        self._vcm_v = volts
        return volts

    def fire_pzt_pulse(self, amplitude_v: float, width_s: float) -> float:
        if not (math.isfinite(amplitude_v) and math.isfinite(width_s)):
            raise ValueError("amplitude_v and width_s must be finite")
        self._pulse = (amplitude_v, width_s)
        return amplitude_v

    def zero_drives(self) -> None:
        self._vcm_v = 0.0
        self._pulse = None

    def advance(self, duration_s: float) -> None:
        """One EXCHANGE: the tick's commands out; in lockstep the board advances duration_s.
        With a realtime board this first waits for the tick's absolute deadline."""
        if self._realtime:
            now = time.perf_counter()
            due = self._next_due if self._next_due is not None else now
            if now < due:
                time.sleep(due - now)
            self._next_due = max(due, time.perf_counter() - 0.1) + duration_s
        while True:
            try:
                op, code, value = self._controls.get_nowait()
            except queue.Empty:
                break
            self._request(MsgType.CONTROL, pr.CONTROL_REQ.pack(op, code, value))
        if not self._link_up and not self._reconnect():
            return
        amplitude, width = self._pulse if self._pulse is not None else (0.0, 0.0)
        self._pulse = None
        seq = self._next_seq()
        dt = 0.0 if self._realtime else duration_s
        self._encoder.pack(seq, self._vcm_v, amplitude, width, dt)
        state = self._transact(MsgType.EXCHANGE, seq, self._encoder.buf)
        if state is not None:
            self._state = state

    @property
    def pulse_active(self) -> bool:
        return self._pulse is not None or bool(self._state.flags & pr.FLAG_PULSE_ACTIVE)

    @property
    def vcm_voltage_v(self) -> float:
        return self._state.vcm_voltage_v

    @property
    def pzt_voltage_v(self) -> float:
        return self._state.pzt_voltage_v

    def fault_detail(self) -> str | None:
        return self._detail if self._latched else None

    def reset_faults(self) -> None:
        """The operator's reset: acknowledge the latched faults here and on the board."""
        if not self._link_up and not self._reconnect(force=True):
            return
        state = self._request(
            MsgType.CONTROL, pr.CONTROL_REQ.pack(pr.ControlOp.CLEAR_LATCHED, 0, 0)
        )
        if state is not None:
            self._latched = StageFault.NONE
            self._detail = None

    def close(self) -> None:
        """Both drives to zero on the board, then the link closed."""
        if self._link_up:
            self._request(MsgType.SET_VCM, pr.SET_VCM_REQ.pack(0.0))
        self._link_up = False
        self.transport.close()

    # --- fault injection on the board (the console's /sim/faults, tests, demos) ---------------
    def inject(self, fault: str, value: float = 0.0) -> None:
        code = CONSOLE_FAULTS.get(fault) or pr.FAULT_NAMES.get(fault)
        if code is None:
            raise ValueError(f"fault must be one of {', '.join(pr.FAULT_NAMES)}, got {fault!r}")
        self._controls.put((pr.ControlOp.INJECT, code, value))

    def clear_faults(self) -> None:
        self._controls.put((pr.ControlOp.CLEAR_INJECTED, 0, 0.0))

    # --- statistics --------------------------------------------------------------------------
    def rtt_recent_s(self) -> np.ndarray:
        return self.rtts_s[: min(self.rtt_count, RTT_HISTORY)].copy()

    def link_stats(self) -> dict[str, Any]:
        rtts = self.rtt_recent_s()
        stats: dict[str, Any] = {f: getattr(self.counters, f) for f in LinkCounters.__slots__}
        stats["link_up"] = self._link_up
        if rtts.size:
            stats["rtt_median_ms"] = float(np.median(rtts)) * 1e3
            stats["rtt_p99_ms"] = float(np.percentile(rtts, 99)) * 1e3
        return stats

    # --- the link ----------------------------------------------------------------------------
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        return self._seq

    def _request(self, kind: MsgType, payload: bytes) -> pr.BoardState | None:
        if not self._link_up:
            return None
        seq = self._next_seq()
        state = self._transact(kind, seq, pr.encode(kind, seq, payload))
        if state is not None:
            self._state = state
        return state

    def _transact(self, kind: int, seq: int, frame: bytes | bytearray) -> pr.BoardState | None:
        """Send, wait, resend with the same seq; None (and the link lost) after the last try."""
        counters = self.counters
        transport = self.transport
        want = kind | pr.REPLY
        try:
            for attempt in range(self.tries):
                if attempt:
                    counters.retries += 1
                transport.write(frame)
                counters.sent += 1
                sent = time.perf_counter()
                deadline = sent + self.reply_timeout_s
                while True:
                    try:
                        reply = self._decoder.next()
                    except pr.ProtocolError as exc:
                        if exc.kind == "crc":
                            counters.crc_errors += 1
                        else:
                            counters.protocol_errors += 1
                        continue
                    if reply is None:
                        left = deadline - time.perf_counter()
                        if left <= 0.0:
                            break
                        data = transport.read(left)
                        if data:
                            self._decoder.feed(data)
                        continue
                    if reply.seq != seq:
                        counters.stale += 1
                        continue
                    if reply.msg_type == MsgType.ERROR | pr.REPLY:
                        counters.refused += 1
                        self.last_refusal = reply.payload.decode(errors="replace")
                        return None
                    if reply.msg_type != want:
                        counters.protocol_errors += 1
                        continue
                    now = time.perf_counter()
                    self.rtts_s[self.rtt_count % RTT_HISTORY] = now - sent
                    self.rtt_count += 1
                    counters.replies += 1
                    return pr.parse_state(reply.payload)
                if attempt == 0 and kind == MsgType.EXCHANGE:
                    counters.missed += 1
        except ConnectionError as exc:
            self._lose_link(f"communication lost with {self.url}: {exc}")
            return None
        except OSError as exc:
            self._lose_link(f"communication lost with {self.url}: {exc.strerror or exc}")
            return None
        except pr.ProtocolError as exc:
            counters.protocol_errors += 1
            self._lose_link(f"communication lost with {self.url}: {exc}")
            return None
        self._lose_link(f"communication lost with {self.url}: no reply in {self.tries} tries")
        return None

    def _lose_link(self, reason: str) -> None:
        self.counters.links_lost += 1
        self._link_up = False
        self._latched |= StageFault.COMMUNICATION
        self._detail = reason
        self._decoder.clear()
        self.transport.close()
        self._retry_at = time.monotonic() + self._backoff

    def _reconnect(self, force: bool = False) -> bool:
        now = time.monotonic()
        if not force and now < self._retry_at:
            return False
        try:
            self.transport.open()
        except OSError:
            self._backoff = min(self._backoff * 2.0, self.backoff_max_s)
            self._retry_at = now + self._backoff
            return False
        self._link_up = True
        self._decoder.clear()
        state = self._request(MsgType.READ_STATUS, b"")
        if state is None:
            return False
        self._backoff = self.backoff_min_s
        self.counters.reconnects += 1
        return True
