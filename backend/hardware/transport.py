"""The links to a controller board: a byte pipe with a deadline on each read, by TCP or over a
serial line (pyserial), chosen by URL, and the plan each link gives a board on its own clock.
backend.hardware.device speaks the wire protocol over one.
"""

from __future__ import annotations

import select
import socket
from abc import ABC, abstractmethod
from typing import Any
from urllib.parse import urlparse

# Ticks of planned commands a realtime board gets, by link and by the priority the console's
# loop got. The plan must outlast the longest pause the host really has, since the loop is
# judged hung when its plan would run out (backend.runtime.loopproc.hang_limit_s): on a shared
# 2-core VM with two CPU hogs beside it the whole machine paused for 40 to 65 ms now and then
# with the loop at SCHED_FIFO, and a loop at normal priority (a user's process, a container) for
# 53 to 93 ms. So 100 ms at real-time priority and 200 ms (the most a plan holds) without; a
# serial line at 4 Mbaud carries about 80 commands a tick, its most. The stale-commands rule
# judges over a window three horizons long, so that one pause the plan covers is no fault
# (backend.runtime.supervisor). --horizon-ms sets it.
TCP_HORIZON_TICKS = 100
SERIAL_HORIZON_TICKS = 80
TCP_HORIZON_TICKS_UNPRIORITISED = 200
SERIAL_HORIZON_TICKS_UNPRIORITISED = 80  # what 4 Mbaud carries each tick at most
# A realtime tick moves about 330 bytes (READINGS and EXCHANGE with their replies): 4 Mbaud
# carries it in 0.8 ms. A USB CDC line (or the emulator's pty) ignores the figure.
DEFAULT_BAUD = 4_000_000


class DeviceError(ConnectionError):
    """The board cannot be reached or refused a request."""


class Transport(ABC):
    """A byte stream to the board."""

    url: str
    default_horizon_ticks = TCP_HORIZON_TICKS  # what the link carries every tick
    unprioritised_horizon_ticks = TCP_HORIZON_TICKS_UNPRIORITISED  # the host without SCHED_FIFO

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
        sock = self._sock
        if sock is None:
            raise ConnectionError("not connected")
        try:
            sent = sock.send(data)  # a frame fits the socket's buffer: one call, no mode change
        except BlockingIOError:
            sent = 0
        if sent < len(data):  # the buffer is full: the rest, blocking
            sock.setblocking(True)
            try:
                sock.sendall(memoryview(data)[sent:])
            finally:
                sock.setblocking(False)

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

    default_horizon_ticks = SERIAL_HORIZON_TICKS
    unprioritised_horizon_ticks = SERIAL_HORIZON_TICKS_UNPRIORITISED

    def __init__(self, path: str, baudrate: int = 0) -> None:
        baudrate = baudrate or DEFAULT_BAUD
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
            raise ValueError(f"{url}: expected serial:///dev/DEVICE[?baud=N]")
        baud = DEFAULT_BAUD
        if parsed.query:
            key, _, value = parsed.query.partition("=")
            if key != "baud" or not value.isdigit() or not 9600 <= int(value) <= 100_000_000:
                raise ValueError(f"{url}: the only option is baud=N, 9600..100000000")
            baud = int(value)
        return SerialTransport(path, baud)
    raise ValueError(f"{url}: expected sim, tcp://HOST:PORT or serial:///dev/DEVICE")
