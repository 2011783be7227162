"""A real stage: a controller board over the wire protocol (docs/protocol.md), by TCP or serial
(the links: backend.hardware.transport).

`DeviceStage` implements the same Stage interface as the simulator. One control tick is one
EXCHANGE round trip, made in advance(): the plan the loop sent (the next tick's command and,
for a board on its own clock, the predicted ones after it) goes out, and the board's state
comes back with every reading it took since the newest one the console has. A reply that does
not come within the timeout is asked for again with the same sequence number (the board answers
a repeat without acting twice); after the last try the link counts as lost, the readings report
StageFault.COMMUNICATION with no position, and advance() reconnects with backoff. The fault stays
latched after reconnection until the operator's reset.
"""

from __future__ import annotations

import math
import queue
import time
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from backend.hardware import protocol as pr
from backend.hardware.protocol import MsgType
from backend.hardware.stage import KEEPALIVE_S, TICK_S, DrivePlan, Stage, StageFault
from backend.hardware.transport import DeviceError, Transport

RTT_HISTORY = 1 << 17
LINK_PATIENCE_S = 0.2  # a realtime board's link is lost after this long without a reply
# The console's fault names (as the simulator's) onto the board's injectable faults.
CONSOLE_FAULTS = {
    "sensor_dropout": pr.Fault.SENSOR_DROPOUT,
    "sensor_out_of_range": pr.Fault.SENSOR_OUT_OF_RANGE,
    "amplifier_overload": pr.Fault.AMPLIFIER_OVERLOAD,
    "pzt_open_circuit": pr.Fault.PZT_OPEN_CIRCUIT,
}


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
        horizon_ticks: int | None = None,
        host_realtime: bool = True,
    ) -> None:
        """horizon_ticks None: the link's own default, longer for a host that did not get
        real-time priority (host_realtime False)."""
        super().__init__(batch=pr.MAX_READINGS)
        if horizon_ticks is None:
            horizon_ticks = (
                transport.default_horizon_ticks
                if host_realtime
                else transport.unprioritised_horizon_ticks
            )
        if not 1 <= horizon_ticks <= pr.MAX_PLAN:
            raise ValueError(f"horizon_ticks must be 1..{pr.MAX_PLAN}, got {horizon_ticks}")
        self.transport = transport
        self.url = transport.url
        self.reply_timeout_s = reply_timeout_s
        self.tries = tries
        self.backoff_min_s, self.backoff_max_s = backoff_s
        self.counters = LinkCounters()
        self.rtts_s = np.zeros(RTT_HISTORY)
        self.rtt_count = 0
        self.depths = np.zeros(pr.DEPTH_NONE + 1, dtype=np.int64)  # plan index played, per tick
        self._horizon = horizon_ticks
        self._decoder = pr.StreamDecoder()
        self._encoder = pr.ExchangeEncoder()
        self._packed = False
        self._zero = DrivePlan()
        self._seq = 0
        self._have_tick = -1
        self._new = 0
        self._pulse: tuple[int, float, float] | None = None  # id, amplitude, width: in flight
        self._pulse_tick = 0
        self._pulse_id = 0
        self._board_dropped = 0
        self._controls: queue.SimpleQueue[tuple[int, int, float]] = queue.SimpleQueue()
        self._link_up = False
        self._latched = StageFault.NONE
        self._detail: str | None = None
        self._retry_at = 0.0
        self._backoff = self.backoff_min_s
        self._state = pr.BoardState(0, 0.0, 0, 0, 0, 0, 0, 0, 0)
        self.last_refusal: str | None = None
        self._other_version_text: str | None = None
        self.phase_s: float | None = None  # how far into its tick the board was, at READINGS
        try:
            transport.open()
        except OSError as exc:
            raise DeviceError(f"cannot reach the stage at {self.url}: {exc}") from None
        self._link_up = True
        # A new session starts from rest: say what a previous one left latched (a console that
        # fell silent: the board's watchdog or horizon), then acknowledge it.
        first = self._request(MsgType.READ_STATUS, b"")
        self.found_latched = StageFault(first.status if first is not None else 0) & (
            StageFault.COMMUNICATION | StageFault.HORIZON
        )
        state = self._request(
            MsgType.CONTROL, pr.CONTROL_REQ.pack(pr.ControlOp.CLEAR_LATCHED, 0, 0)
        )
        if state is None:
            refusal = f"the stage at {self.url} refused: {self.last_refusal}"
            message = (
                self._version_problem()
                or (refusal if self.last_refusal else None)
                or self._detail
                or f"no reply from {self.url}"
            )
            transport.close()
            raise DeviceError(message)
        self._realtime = bool(state.flags & pr.FLAG_REALTIME)
        self._board_dropped = state.pulses_dropped
        if self._realtime:
            # A resend must reach a board on its own clock before its plan runs out.
            horizon_s = horizon_ticks * TICK_S
            self.reply_timeout_s = min(reply_timeout_s, horizon_s / (tries + 1))
            # Such a board plays its plan through a host's or a link's hiccup, and zeroes its
            # drives by itself when the plan runs out: keep asking (the same frame) for as long
            # as its heartbeat watchdog would wait, and only then call the link lost.
            self.tries = max(tries, math.ceil(LINK_PATIENCE_S / self.reply_timeout_s))

    def found_text(self) -> str | None:
        """What the board had latched when this session began, in words (None: nothing)."""
        if not self.found_latched:
            return None
        what = []
        if self.found_latched & StageFault.HORIZON:
            what.append("played the last command of its plan and zeroed the drives")
        if self.found_latched & StageFault.COMMUNICATION:
            what.append("heard nothing for its watchdog time and zeroed the drives")
        return f"the board at {self.url} had " + " and ".join(what)

    # --- the Stage interface -----------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self._state.time_s

    @property
    def realtime(self) -> bool:
        return self._realtime

    @property
    def horizon_ticks(self) -> int:
        return self._horizon if self._realtime else 1

    def collect(self) -> int:
        n, self._new = self._new, 0
        return n

    def send(self, plan: DrivePlan) -> None:
        """Pack the next EXCHANGE: the plan from the newest reading's tick on. A new pulse gets
        the next id and rides in every plan until the board says it fired or dropped it."""
        if plan.pulse_amplitude_v > 0.0 and self._pulse is None:
            self._pulse_id = (self._pulse_id + 1) & 0xFFFFFFFF
            self._pulse = (self._pulse_id, plan.pulse_amplitude_v, plan.pulse_width_s)
            self._pulse_tick = self._have_tick  # as soon as it can: late by a tick or two at most
        pulse_id, amplitude, width = self._pulse if self._pulse is not None else (0, 0.0, 0.0)
        self._encoder.pack(
            self._next_seq(),
            self._have_tick,
            0 if self._realtime else 1,
            max(self._have_tick, 0),
            plan.vcm_v,
            min(plan.count, self.horizon_ticks),
            pulse_id,
            self._pulse_tick,
            amplitude,
            width,
        )
        self._packed = True

    def zero_drives(self) -> None:
        self._pulse = None
        self._zero.zero(self.horizon_ticks)
        self.send(self._zero)

    def refresh(self) -> None:
        """A board on its own clock: the readings it took since the newest one we have, asked
        for just before the loop computes (so the plan that follows answers fresh readings)."""
        if not self._realtime or not self._link_up:
            return
        seq = self._next_seq()
        frame = pr.encode(MsgType.READINGS, seq, pr.READINGS_REQ.pack(self._have_tick))
        reply = self._transact(MsgType.READINGS, seq, frame)
        if reply is not None:
            self.phase_s = self._take(reply).phase_us * 1e-6

    def advance(self) -> None:
        """The exchange: the packed plan out, the board's state and new readings back. In
        lockstep the board plays one tick first; on its own clock it has played them already
        and applies the plan's command for its current tick on arrival."""
        while True:
            try:
                op, code, value = self._controls.get_nowait()
            except queue.Empty:
                break
            self._request(MsgType.CONTROL, pr.CONTROL_REQ.pack(op, code, value))
        if not self._link_up and not self._reconnect():
            self._blind_tick()
            return
        if not self._packed:
            self._zero.zero(self.horizon_ticks)
            self.send(self._zero)
        self._packed = False
        view = self._encoder.buf[: self._encoder.size]
        seq = pr.HEADER.unpack_from(view, 0)[3]
        reply = self._transact(MsgType.EXCHANGE, seq, view)
        if reply is None:
            self._blind_tick()
            return
        self._take(reply)

    def _take(self, payload: bytes) -> pr.BoardState:
        """The state, and the readings after the newest one already taken, appended to those
        not yet collected."""
        state, n = pr.parse_state(payload)
        self._state = state
        if self._pulse is not None and state.last_pulse_id >= self._pulse[0]:
            self._pulse = None
        if self._pulse is None and state.last_pulse_id > self._pulse_id:
            # A board that ran before this console (a console restarted, a link re-made) has
            # fired pulses with ids ours would repeat: it takes only newer ones, so every
            # pulse of the new console was ignored.
            self._pulse_id = state.last_pulse_id
        if state.pulses_dropped != self._board_dropped:
            self.pulses_dropped += (state.pulses_dropped - self._board_dropped) & 0xFFFFFFFF
            self._board_dropped = state.pulses_dropped
        first_tick = state.tick - n + 1
        latched = int(self._latched)
        count = self._new
        room = len(self.readings)
        for k in range(n):
            tick = first_tick + k
            if tick <= self._have_tick:
                continue
            position, current, vcm, pzt, status, depth = pr.READING.unpack_from(
                payload, pr.STATE_HEAD.size + k * pr.READING.size
            )
            if count == room:  # more than a batch waiting: keep the newest
                self.readings.append(self.readings.pop(0))
                count -= 1
            r = self.readings[count]
            r.time_s = tick * TICK_S
            r.position_m = position
            r.coil_current_a = current
            r.vcm_voltage_v = vcm
            r.pzt_voltage_v = pzt
            r.faults = status | latched
            r.plan_depth = depth if depth != pr.DEPTH_NONE else 0
            self.depths[depth] += 1
            count += 1
            self._have_tick = tick
        self._new = count
        return state

    def _blind_tick(self) -> None:
        """No reply: one reading that says so (no position), at the next tick's time."""
        self._new = 0
        r = self.readings[0]
        r.time_s = self._state.time_s + TICK_S
        self._state = self._state._replace(time_s=r.time_s)
        r.position_m = math.nan
        r.coil_current_a = math.nan
        r.vcm_voltage_v = 0.0
        r.pzt_voltage_v = 0.0
        r.faults = int(self._latched | StageFault.COMMUNICATION)
        self._new = 1

    def fault_detail(self) -> str | None:
        if self._latched:
            return self._detail
        status = StageFault(self._state.status)
        if status & StageFault.HORIZON:
            return (
                f"the board at {self.url} played the last of its {self._horizon} planned "
                "commands before the next exchange came: the console fell silent for longer "
                "than the command horizon"
            )
        if status & StageFault.COMMUNICATION:
            return f"the board at {self.url} heard nothing for its watchdog time"
        return None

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
            self._request(MsgType.CONTROL, pr.CONTROL_REQ.pack(pr.ControlOp.ZERO_DRIVES, 0, 0))
        self._link_up = False
        self.transport.close()

    # --- fault injection on the board (the console's /sim/faults, tests, demos) ---------------
    @property
    def can_inject(self) -> bool:
        return True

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
        stats["url"] = self.url
        stats["realtime"] = self._realtime
        stats["horizon_ticks"] = self.horizon_ticks
        stats["pulses_dropped"] = self.pulses_dropped
        stats["board_phase_us"] = None if self.phase_s is None else round(self.phase_s * 1e6)
        if rtts.size:
            stats["rtt_median_ms"] = float(np.median(rtts)) * 1e3
            stats["rtt_p99_ms"] = float(np.percentile(rtts, 99)) * 1e3
            stats["rtt_max_ms"] = float(rtts.max()) * 1e3
        played = np.flatnonzero(self.depths[: pr.DEPTH_NONE])
        stats["horizon_depths"] = {int(k): int(self.depths[k]) for k in played}
        stats["ticks_unplanned"] = int(self.depths[pr.DEPTH_NONE])
        return stats

    # --- the link ----------------------------------------------------------------------------
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        return self._seq

    def _request(self, kind: MsgType, payload: bytes) -> pr.BoardState | None:
        if not self._link_up:
            return None
        seq = self._next_seq()
        reply = self._transact(kind, seq, pr.encode(kind, seq, payload))
        if reply is None:
            return None
        return self._take(reply)

    def _version_problem(self) -> str | None:
        """Whether the board speaks another protocol version: asked in the oldest framing (a
        version 1 READ_STATUS), so an old board answers and the message can say so."""
        if self._decoder.last_bad_seq is None and not self._probe_old_version():
            return None
        return (
            f"the stage at {self.url} speaks another version of the wire protocol: "
            f"{self._other_version_text or 'unknown'}; this console speaks version "
            f"{pr.VERSION}. Update the board's firmware (docs/protocol.md) or use a console "
            "of its version"
        )

    def _probe_old_version(self) -> bool:
        probe = bytearray(pr.HEADER_SIZE + pr.CRC_SIZE)
        pr.HEADER.pack_into(probe, 0, pr.MAGIC, 1, MsgType.READ_STATUS, 0, 0, 0)
        pr.CRC.pack_into(probe, pr.HEADER_SIZE, zlib.crc32(bytes(probe[: pr.HEADER_SIZE])))
        try:
            self.transport.open()
            self._decoder.clear()
            self.transport.write(probe)
            deadline = time.perf_counter() + self.reply_timeout_s
            while time.perf_counter() < deadline:
                data = self.transport.read(deadline - time.perf_counter())
                if not data:
                    continue
                self._decoder.feed(data)
                try:
                    self._decoder.next()
                except pr.ProtocolError as exc:
                    if exc.kind == "version":
                        self._other_version_text = f"version {exc.version}"
                        return True
        except OSError:
            return False
        return False

    def _transact(self, kind: int, seq: int, frame: bytes | bytearray) -> bytes | None:
        """Send, wait, resend with the same seq; the reply's payload, or None (and the link
        lost) after the last try."""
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
                        if exc.kind == "version":
                            self._other_version_text = f"version {exc.version}"
                        continue
                    if reply is None:
                        left = deadline - time.perf_counter()
                        if left <= 0.0:
                            break
                        data = transport.read(min(left, KEEPALIVE_S))
                        if data:
                            self._decoder.feed(data)
                        elif self.keepalive is not None:
                            self.keepalive()
                        continue
                    if reply.seq != seq:
                        counters.stale += 1
                        continue
                    if reply.msg_type == MsgType.ERROR | pr.REPLY:
                        counters.refused += 1
                        self.last_refusal = reply.payload.decode(errors="replace")
                        if "wire protocol version" in self.last_refusal:
                            self._other_version_text = self.last_refusal
                            self._decoder.last_bad_seq = seq
                        return None
                    if reply.msg_type != want:
                        counters.protocol_errors += 1
                        continue
                    now = time.perf_counter()
                    self.rtts_s[self.rtt_count % RTT_HISTORY] = now - sent
                    self.rtt_count += 1
                    counters.replies += 1
                    return reply.payload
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
        waited = f" ({self.tries * self.reply_timeout_s * 1e3:.0f} ms)" if self._realtime else ""
        self._lose_link(
            f"communication lost with {self.url}: no reply in {self.tries} tries{waited}"
        )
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
        if state.tick < self._have_tick:  # a board that restarted counts from zero again
            self._have_tick = -1
        self._pulse = None
        self._board_dropped = state.pulses_dropped
        self._backoff = self.backoff_min_s
        self.counters.reconnects += 1
        return True
