"""The wire protocol between the console and a stage controller board (docs/protocol.md).

A frame is a 12-byte header (magic, version, message type, sequence number, payload length), the
payload, and a CRC-32 over header and payload, all little-endian. One control tick is one round
trip: an EXCHANGE request carries the drive commands (and, in lockstep, the interval to advance)
and its reply carries the board's state. Every reply echoes the sequence number of its request.

The per-tick path packs into preallocated buffers and checks only magic, version, length and CRC.
"""

from __future__ import annotations

import enum
import struct
import zlib
from typing import NamedTuple

MAGIC = 0x5A50  # b"PZ" little-endian
VERSION = 1
HEADER = struct.Struct("<HBBIHH")  # magic, version, type, seq, payload length, reserved
CRC = struct.Struct("<I")
HEADER_SIZE = HEADER.size  # 12
CRC_SIZE = CRC.size
MAX_PAYLOAD = 512
REPLY = 0x80


class MsgType(enum.IntEnum):
    HEARTBEAT = 0x01
    READ_SENSOR = 0x02
    SET_VCM = 0x03
    FIRE_PZT = 0x04
    READ_STATUS = 0x05
    EXCHANGE = 0x06
    CONTROL = 0x07
    ERROR = 0x7F  # reply only: the request was understood but refused


class ControlOp(enum.IntEnum):
    INJECT = 1
    CLEAR_INJECTED = 2  # end every injected fault
    CLEAR_LATCHED = 3  # acknowledge latched faults (communication timeout)


class Fault(enum.IntEnum):
    """Injectable faults (CONTROL INJECT); value carries a parameter where one is needed."""

    SENSOR_DROPOUT = 1
    NOISE_BURST = 2  # value: spike amplitude, m (default 50e-6)
    FRICTION_X3 = 3
    PZT_OPEN_CIRCUIT = 4
    AMPLIFIER_OVERLOAD = 5
    DELAY_FRAMES = 6  # value: delay, ms
    DROP_FRAMES = 7  # value: probability (< 1) or every N-th (>= 1)
    CORRUPT_FRAMES = 8  # value: probability (< 1) or every N-th (>= 1)
    OVER_TEMPERATURE = 9
    CURRENT_LIMIT = 10
    SENSOR_OUT_OF_RANGE = 11


FAULT_NAMES = {f.name.lower(): f for f in Fault}

# Payloads.
EXCHANGE_REQ = struct.Struct("<dddd")  # vcm_v, pulse_amplitude_v (0: none), pulse_width_s, dt_s
SET_VCM_REQ = struct.Struct("<d")
FIRE_PZT_REQ = struct.Struct("<dd")
CONTROL_REQ = struct.Struct("<BBd")  # op, fault, value
STATE = struct.Struct("<dddIddB")  # time_s, position_m, current_a, status, vcm_v, pzt_v, flags
FLAG_PULSE_ACTIVE = 1
FLAG_REALTIME = 2

EXCHANGE_FRAME_SIZE = HEADER_SIZE + EXCHANGE_REQ.size + CRC_SIZE
STATE_FRAME_SIZE = HEADER_SIZE + STATE.size + CRC_SIZE


class ProtocolError(ValueError):
    """A frame that cannot be accepted: bad magic, version, length or CRC."""

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind  # "magic", "version", "length", "crc", "type", "payload"
        super().__init__(message)


class Frame(NamedTuple):
    msg_type: int
    seq: int
    payload: bytes


class BoardState(NamedTuple):
    time_s: float
    position_m: float
    coil_current_a: float
    status: int
    vcm_voltage_v: float
    pzt_voltage_v: float
    flags: int


def encode(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """One frame as bytes (for the infrequent requests; the tick uses ExchangeEncoder)."""
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError("length", f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    buf = bytearray(HEADER_SIZE + len(payload) + CRC_SIZE)
    HEADER.pack_into(buf, 0, MAGIC, VERSION, msg_type, seq & 0xFFFFFFFF, len(payload), 0)
    buf[HEADER_SIZE : HEADER_SIZE + len(payload)] = payload
    end = HEADER_SIZE + len(payload)
    CRC.pack_into(buf, end, zlib.crc32(memoryview(buf)[:end]))
    return bytes(buf)


def check_header(data: bytes | bytearray | memoryview) -> tuple[int, int, int]:
    """(type, seq, payload length) of a header, or ProtocolError."""
    magic, version, msg_type, seq, length, _ = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise ProtocolError("magic", f"bad magic 0x{magic:04x}")
    if version != VERSION:
        raise ProtocolError("version", f"protocol version {version}, expected {VERSION}")
    if length > MAX_PAYLOAD:
        raise ProtocolError("length", f"payload length {length} exceeds {MAX_PAYLOAD}")
    return msg_type, seq, length


def decode(data: bytes | bytearray | memoryview) -> Frame:
    """One complete frame from bytes, or ProtocolError."""
    if len(data) < HEADER_SIZE + CRC_SIZE:
        raise ProtocolError("length", f"frame of {len(data)} bytes is shorter than a header")
    msg_type, seq, length = check_header(data)
    end = HEADER_SIZE + length
    if len(data) != end + CRC_SIZE:
        raise ProtocolError("length", f"frame of {len(data)} bytes, header says {end + CRC_SIZE}")
    (crc,) = CRC.unpack_from(data, end)
    if zlib.crc32(memoryview(data)[:end]) != crc:
        raise ProtocolError("crc", f"CRC mismatch in frame seq {seq}")
    return Frame(msg_type, seq, bytes(data[HEADER_SIZE:end]))


class StreamDecoder:
    """Frames out of a byte stream (TCP or serial). After a bad frame it resynchronizes on the
    next magic, so one corrupted frame costs one frame."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> None:
        self._buf += data

    def clear(self) -> None:
        self._buf.clear()

    def next(self) -> Frame | None:
        """The next frame, None if more bytes are needed, or ProtocolError for a bad one."""
        buf = self._buf
        while True:
            if len(buf) < HEADER_SIZE:
                return None
            try:
                _, _, length = check_header(buf)
            except ProtocolError:
                self._skip()
                raise
            total = HEADER_SIZE + length + CRC_SIZE
            if len(buf) < total:
                return None
            try:
                frame = decode(bytes(buf[:total]))
            except ProtocolError:
                self._skip()
                raise
            del buf[:total]
            return frame

    def _skip(self) -> None:
        """Drop bytes up to the next possible magic after the start."""
        at = self._buf.find(MAGIC.to_bytes(2, "little"), 1)
        del self._buf[: at if at > 0 else len(self._buf)]


class ExchangeEncoder:
    """The per-tick EXCHANGE request, packed in place into one preallocated buffer."""

    def __init__(self) -> None:
        self.buf = bytearray(EXCHANGE_FRAME_SIZE)
        self._view = memoryview(self.buf)
        self._end = HEADER_SIZE + EXCHANGE_REQ.size

    def pack(self, seq: int, vcm_v: float, amplitude_v: float, width_s: float, dt_s: float) -> None:
        buf = self.buf
        HEADER.pack_into(buf, 0, MAGIC, VERSION, MsgType.EXCHANGE, seq, EXCHANGE_REQ.size, 0)
        EXCHANGE_REQ.pack_into(buf, HEADER_SIZE, vcm_v, amplitude_v, width_s, dt_s)
        CRC.pack_into(buf, self._end, zlib.crc32(self._view[: self._end]))


def state_payload(state: BoardState) -> bytes:
    return STATE.pack(*state)


def parse_state(payload: bytes) -> BoardState:
    if len(payload) != STATE.size:
        raise ProtocolError("payload", f"state payload of {len(payload)} bytes, not {STATE.size}")
    return BoardState(*STATE.unpack(payload))
