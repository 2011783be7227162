"""The wire protocol between the console and a stage controller board (docs/protocol.md).

A frame is a 12-byte header (magic, version, message type, sequence number, payload length), the
payload, and a CRC-32 over header and payload, all little-endian. One control tick is one round
trip: an EXCHANGE request carries a plan (the VCM command for each of the next ticks, from a
given board tick on, and at most one numbered PZT pulse) and its reply carries the board's state
and every reading it took since the newest one the console has. The board plays the plan on its
own clock, so a late exchange costs nothing until the plan runs out. Every reply echoes the
sequence number of its request.

The per-tick path packs into preallocated buffers and checks only magic, version, length and CRC.
"""

from __future__ import annotations

import enum
import struct
import zlib
from typing import NamedTuple

import numpy as np

MAGIC = 0x5A50  # b"PZ" little-endian
VERSION = 2
HEADER = struct.Struct("<HBBIHH")  # magic, version, type, seq, payload length, reserved
CRC = struct.Struct("<I")
HEADER_SIZE = HEADER.size  # 12
CRC_SIZE = CRC.size
MAX_PAYLOAD = 2048
REPLY = 0x80
MAX_PLAN = 200  # VCM commands in one plan
MAX_READINGS = 64  # readings in one reply
PULSE_LATE_TICKS = 2  # a pulse that reaches the board later than this after its tick is dropped
VCM_COUNTS_PER_V = 32767 / 10.0  # VCM commands travel as int16: 10 V full scale


class MsgType(enum.IntEnum):
    HEARTBEAT = 0x01
    READ_STATUS = 0x05
    EXCHANGE = 0x06
    CONTROL = 0x07
    READINGS = 0x08  # the readings after have_tick (a board on its own clock; feeds the watchdog)
    ERROR = 0x7F  # reply only: the request was understood but refused


class ControlOp(enum.IntEnum):
    INJECT = 1
    CLEAR_INJECTED = 2  # end every injected fault
    CLEAR_LATCHED = 3  # acknowledge latched faults (watchdog, horizon)
    ZERO_DRIVES = 4  # both drives to zero now, the plan dropped (no fault latched)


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
# EXCHANGE: have_tick, advance_ticks, plan_start, count, pulse_id, pulse_tick, pulse amplitude,
# pulse width; then `count` int16 VCM commands.
EXCHANGE_HEAD = struct.Struct("<qHqHIqff")
CONTROL_REQ = struct.Struct("<BBd")  # op, fault, value
READINGS_REQ = struct.Struct("<q")  # have_tick
# State: tick, time_s, status, flags, last_pulse_id, pulses_fired, pulses_dropped, plan_left,
# phase_us (how far into its current tick the board was), readings; then each reading:
# position_m, current_a, vcm_v, pzt_v, status (its own fault bits), depth (plan index played).
STATE_HEAD = struct.Struct("<qdIBIIIHHB")
READING = struct.Struct("<dfffHB")
FLAG_PULSE_ACTIVE = 1
FLAG_REALTIME = 2
DEPTH_NONE = 255  # the interval before this reading was played with no plan (drives at zero)

EXCHANGE_MAX_FRAME = HEADER_SIZE + EXCHANGE_HEAD.size + 2 * MAX_PLAN + CRC_SIZE


class ProtocolError(ValueError):
    """A frame that cannot be accepted: bad magic, version, length or CRC."""

    def __init__(self, kind: str, message: str, version: int | None = None) -> None:
        self.kind = kind  # "magic", "version", "length", "crc", "type", "payload"
        self.version = version  # the version a frame of the wrong version claimed
        super().__init__(message)


class Frame(NamedTuple):
    msg_type: int
    seq: int
    payload: bytes


class BoardState(NamedTuple):
    tick: int  # the board tick of the newest reading
    time_s: float
    status: int
    flags: int
    last_pulse_id: int  # the newest pulse id the board has fired or dropped
    pulses_fired: int
    pulses_dropped: int
    plan_left: int  # planned commands still ahead of the board's tick
    phase_us: int  # how far into its current tick the board was when it answered


class Plan(NamedTuple):
    have_tick: int
    advance_ticks: int
    start: int
    length: int
    pulse_id: int
    pulse_tick: int
    pulse_amplitude_v: float
    pulse_width_s: float
    vcm_counts: np.ndarray  # int16


def version_message(theirs: int) -> str:
    return (
        f"wire protocol version {theirs} is not supported: this side speaks version {VERSION}; "
        "update the board's firmware or the console so that both speak the same version"
    )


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
        raise ProtocolError("version", version_message(version), version)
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
    next magic, so one corrupted frame costs one frame. A frame of another protocol version is
    reported (ProtocolError kind "version", with its seq in `last_bad_seq`) and skipped whole."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.last_bad_seq: int | None = None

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
            except ProtocolError as exc:
                if exc.kind == "version":
                    self._skip_other_version()
                else:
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

    def _skip_other_version(self) -> None:
        """A frame of another version: its header has the same layout, so skip it whole."""
        _, _, _, seq, length, _ = HEADER.unpack_from(self._buf, 0)
        self.last_bad_seq = seq
        total = HEADER_SIZE + length + CRC_SIZE
        if length <= MAX_PAYLOAD and len(self._buf) >= total:
            del self._buf[:total]
        else:
            self._skip()


class ExchangeEncoder:
    """The per-tick EXCHANGE request, packed in place into one preallocated buffer."""

    def __init__(self) -> None:
        self.buf = bytearray(EXCHANGE_MAX_FRAME)
        self._view = memoryview(self.buf)
        self._counts = np.frombuffer(
            self.buf, dtype="<i2", count=MAX_PLAN, offset=HEADER_SIZE + EXCHANGE_HEAD.size
        )
        self._scaled = np.zeros(MAX_PLAN)
        self.size = 0

    def pack(
        self,
        seq: int,
        have_tick: int,
        advance_ticks: int,
        plan_start: int,
        vcm_v: np.ndarray,
        count: int,
        pulse_id: int,
        pulse_tick: int,
        pulse_amplitude_v: float,
        pulse_width_s: float,
    ) -> memoryview:
        """The frame for these values; a view of the buffer, valid until the next pack."""
        count = min(max(count, 1), MAX_PLAN)
        scaled = self._scaled[:count]
        np.multiply(vcm_v[:count], VCM_COUNTS_PER_V, out=scaled)
        np.maximum(scaled, -32767.0, out=scaled)  # np.clip costs several times as much
        np.minimum(scaled, 32767.0, out=scaled)
        np.rint(scaled, out=scaled)
        self._counts[:count] = scaled
        length = EXCHANGE_HEAD.size + 2 * count
        buf = self.buf
        HEADER.pack_into(buf, 0, MAGIC, VERSION, MsgType.EXCHANGE, seq, length, 0)
        EXCHANGE_HEAD.pack_into(
            buf,
            HEADER_SIZE,
            have_tick,
            advance_ticks,
            plan_start,
            count,
            pulse_id,
            pulse_tick,
            pulse_amplitude_v,
            pulse_width_s,
        )
        end = HEADER_SIZE + length
        CRC.pack_into(buf, end, zlib.crc32(self._view[:end]))
        self.size = end + CRC_SIZE
        return self._view[: self.size]


def parse_plan(payload: bytes) -> Plan:
    """An EXCHANGE request's plan, or ProtocolError naming what is wrong with it."""
    if len(payload) < EXCHANGE_HEAD.size:
        raise ProtocolError("payload", f"EXCHANGE payload of {len(payload)} bytes is too short")
    have, advance, start, count, pulse_id, pulse_tick, amplitude, width = EXCHANGE_HEAD.unpack_from(
        payload, 0
    )
    if not 1 <= count <= MAX_PLAN:
        raise ProtocolError("payload", f"plan of {count} commands; 1 to {MAX_PLAN} allowed")
    if len(payload) != EXCHANGE_HEAD.size + 2 * count:
        raise ProtocolError(
            "payload", f"EXCHANGE payload of {len(payload)} bytes does not hold {count} commands"
        )
    counts = np.frombuffer(payload, dtype="<i2", count=count, offset=EXCHANGE_HEAD.size)
    return Plan(have, advance, start, count, pulse_id, pulse_tick, amplitude, width, counts)


def state_payload(state: BoardState, readings: bytes, n_readings: int) -> bytes:
    return STATE_HEAD.pack(*state, n_readings) + readings


def parse_state(payload: bytes | memoryview) -> tuple[BoardState, int]:
    """The board's state and how many readings follow it (at offset STATE_HEAD.size)."""
    if len(payload) < STATE_HEAD.size:
        raise ProtocolError("payload", f"state payload of {len(payload)} bytes is too short")
    *head, n = STATE_HEAD.unpack_from(payload, 0)
    if len(payload) != STATE_HEAD.size + n * READING.size:
        raise ProtocolError(
            "payload", f"state payload of {len(payload)} bytes does not hold {n} readings"
        )
    return BoardState(*head), n
