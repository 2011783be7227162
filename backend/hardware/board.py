"""The emulated controller board: the simulator behind the wire protocol's requests.

It stands in for the real board (DACs, amplifiers, sensor ADC). In lockstep it plays exactly
the ticks each EXCHANGE asks for, so runs are deterministic; in realtime it plays one tick per
millisecond of its own clock, from the console's plan (the commands for the coming ticks), and
keeps its readings for the console to collect. Past the plan's end it zeroes both drives and
latches the horizon fault; a heartbeat watchdog on the wall clock zeroes both drives when the
console falls silent and latches the communication fault. Both stay latched until cleared.

Faults are injected by name (parse_fault: the emulator's --fault NAME[=VALUE]) or by CONTROL
requests. backend.hardware.emulator serves a Board over TCP and a pty.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np

from backend.hardware import protocol as pr
from backend.hardware.protocol import Fault, MsgType
from backend.hardware.stage import TICK_S, StageFault
from sim import SimStage, SimulatorStalled, StageParams

MAX_LOCKSTEP_TICKS = 100
DEFAULT_WATCHDOG_S = 0.25
RING = 256  # readings the board keeps for a late console
READINGS = pr.MAX_READINGS
DEFAULT_SPIKE_M = 50e-6
# A real board's clock never waits for its host; this one runs on the host, and when the host
# does not run it (a VM's vCPU taken away, a busy machine and no real-time priority) it wakes up
# behind its own deadlines. Playing the ticks it missed all at once would play them on the plan
# that was in force before the stall, as if the console had been late by the whole stall, though
# the console was usually stopped with it: seen as "commands reach the board too late" faults
# on CI hosts with heavy steal (reproduced by freezing the emulator and the loop together 15 ms
# in every 25). So the emulator catches up at most OWN_STALL_S and holds its clock for the rest,
# counting each hold: the console's lateness with the emulator on time (the console alone
# frozen, replies delayed) is played exactly as before.
OWN_STALL_S = 0.002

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
    | StageFault.HORIZON
    | StageFault.SIMULATOR
)
_DRIVES_OFF = int(DRIVES_OFF)
_OUT_OF_RANGE = int(StageFault.SENSOR_OUT_OF_RANGE)
_STATUS_BITS = {fault: int(bit) for fault, bit in STATUS_OF.items()}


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
    horizon_trips: int = 0
    version_refused: int = 0
    clock_holds: int = 0  # the emulator woke more than OWN_STALL_S behind its clock
    clock_held_s: float = 0.0  # board time not played because of them


@dataclass
class Board:
    """The board's logic, free of I/O: frames in, reply frames out, one `play()` per tick.

    `tick` numbers the board's readings: reading k is the state at k ms of board time, and the
    interval from reading k to k + 1 is played with the plan's command for tick k. The newest
    RING readings are kept, so a late console gets every one it missed."""

    params: StageParams
    seed: int = 0
    realtime: bool = False
    watchdog_s: float = DEFAULT_WATCHDOG_S
    counters: BoardCounters = field(default_factory=BoardCounters)

    def __post_init__(self) -> None:
        self.sim = SimStage(self.params, seed=self.seed)
        self.injected: dict[Fault, float] = {}
        self.latched = StageFault.NONE
        self._rng = np.random.default_rng(self.seed + 1)
        self._heard_wall: float | None = None  # the watchdog is armed by the first heartbeat
        self._link_counts: dict[Fault, int] = {}
        self._next_tick: float | None = None
        self.tick = 0
        self._pos = np.zeros(RING)
        self._cur = np.zeros(RING, dtype=np.float32)
        self._vcm = np.zeros(RING, dtype=np.float32)
        self._pzt = np.zeros(RING, dtype=np.float32)
        self._depth = np.full(RING, pr.DEPTH_NONE, dtype=np.uint8)
        self._status = np.zeros(RING, dtype=np.uint16)
        self._sub_s = 0.0  # physics already run within the current tick (a plan mid-tick)
        # The coil drive integrated over the current tick (V s, and s): a plan mid-tick changes
        # the drive part of the way through, and a reading reports the tick's mean.
        self._vcm_vs = 0.0
        self._vcm_s = 0.0
        self._plan_tick = 0  # the board's tick when the newest plan came
        self._depth_now = pr.DEPTH_NONE  # the plan index the current tick is played with
        self.horizon_trip: tuple[int, int, int] | None = None  # tick, last plan's tick, its end
        self._plan_start = 0
        self._plan_count = 0
        self._plan_driving = False
        self._plan_v = np.zeros(pr.MAX_PLAN)
        self._pulse: tuple[int, int, float, float] | None = None  # id, tick, amplitude, width
        self.last_pulse_id = 0
        self.pulses_fired = 0
        self.pulses_dropped = 0
        self._out_of_range = False
        self.sim.advance(0.0)  # load the compiled physics before the first frame
        self._sample()
        self._begin_tick()

    # --- faults ------------------------------------------------------------------------------
    def inject(self, fault: Fault, value: float = 0.0) -> None:
        self.injected[fault] = value
        if fault in STATUS_OF and fault not in (Fault.SENSOR_DROPOUT, Fault.SENSOR_OUT_OF_RANGE):
            self._drives_off()
        if fault is Fault.FRICTION_X3:
            self.sim.scale_friction(3.0)

    def clear_injected(self) -> None:
        self.injected.clear()
        self.sim.scale_friction(1.0)

    def status(self) -> StageFault:
        return StageFault(self._bits())

    def _bits(self) -> int:
        """status() as a plain int: it is asked several times a tick, and flag enums are slow."""
        bits = int(self.latched)
        if self.injected:
            for fault, bit in _STATUS_BITS.items():
                if fault in self.injected:
                    bits |= bit
        if self._out_of_range:
            bits |= _OUT_OF_RANGE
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

    def _drives_off(self) -> None:
        """Both drives to zero at once and the plan dropped: a pulse under way is cut."""
        self._plan_count = 0
        self._pulse = None
        self.sim.set_vcm_voltage(0.0)
        self.sim.cut_pzt_pulse()

    # --- time --------------------------------------------------------------------------------
    def poll(self, now: float) -> None:
        """Wall-clock duties: the watchdog, and the physics in realtime mode."""
        if self._heard_wall is not None and now - self._heard_wall > self.watchdog_s:
            self._drives_off()
            self.latched |= StageFault.COMMUNICATION
            self._heard_wall = None
            self.counters.watchdog_trips += 1
        if self.realtime:
            if self._next_tick is None:
                self._next_tick = now + TICK_S  # the end of tick 0
            behind = now - self._next_tick
            if behind > OWN_STALL_S:  # the host did not run the emulator: hold its clock
                held = behind - OWN_STALL_S
                self._next_tick += held
                self.counters.clock_holds += 1
                self.counters.clock_held_s += held
            while self._next_tick <= now:
                self.play()
                self._next_tick += TICK_S

    def next_deadline(self, now: float) -> float:
        deadline = now + 0.01
        if self._heard_wall is not None:
            deadline = min(deadline, self._heard_wall + self.watchdog_s)
        if self.realtime and self._next_tick is not None:
            deadline = min(deadline, self._next_tick)
        return deadline

    def play(self) -> None:
        """The end of a tick: the physics for the rest of it on the command in force, the
        reading at its end, and (on its own clock) the next tick begun on its planned command.
        In lockstep the next exchange begins it, with the plan it brings."""
        self._advance(TICK_S - self._sub_s)
        self._sub_s = 0.0
        self.tick += 1
        self._depth[self.tick % RING] = self._depth_now
        self._sample()
        if self.realtime:
            self._begin_tick()

    def _begin_tick(self) -> None:
        """The command for the current tick from the plan (or zero past its end), and a pulse
        that is due. Called as a tick begins, and again when a plan comes during it."""
        tick = self.tick
        off = bool(self._bits() & _DRIVES_OFF)
        index = tick - self._plan_start
        depth = pr.DEPTH_NONE
        vcm = 0.0
        if self._plan_count:
            if 0 <= index < self._plan_count:
                vcm = float(self._plan_v[index])
                depth = min(index, pr.DEPTH_NONE - 1)
            elif index >= self._plan_count:
                # The plan ran out. Driving (any command of it not zero, or a pulse pending),
                # that is a lost console: zero and latch; a plan of zeros (a console at rest)
                # simply ends.
                if self._plan_driving or self._pulse is not None:
                    self.latched |= StageFault.HORIZON
                    self.counters.horizon_trips += 1
                    end = self._plan_start + self._plan_count
                    self.horizon_trip = (tick, self._plan_tick, end)
                self._plan_count = 0
                self._pulse = None
                off = True
        self._depth_now = depth
        if off:
            self._drives_off()
        else:
            self.sim.set_vcm_voltage(vcm)
            self._due_pulse(tick)

    def _advance(self, duration_s: float) -> None:
        """The physics; a stalled simulator is the board's own fault (drives off, latched)."""
        if self.latched & StageFault.SIMULATOR:
            return
        self._vcm_vs += self.sim.vcm_voltage_v * duration_s
        self._vcm_s += duration_s
        try:
            self.sim.advance(duration_s)
        except SimulatorStalled:
            self.latched |= StageFault.SIMULATOR
            self.sim.set_vcm_voltage(0.0)

    def _due_pulse(self, tick: int) -> None:
        pulse = self._pulse
        if pulse is None or tick < pulse[1]:
            return
        pulse_id, pulse_tick, amplitude, width = pulse
        self._pulse = None
        self.last_pulse_id = pulse_id
        if tick - pulse_tick > pr.PULSE_LATE_TICKS or self.sim.pulse_active:
            self.pulses_dropped += 1
            return
        self.pulses_fired += 1
        if Fault.PZT_OPEN_CIRCUIT not in self.injected:
            self.sim.fire_pzt_pulse(amplitude, width)

    def _sample(self) -> None:
        r = self.sim.read()
        self._out_of_range = r.out_of_range
        position = r.position_m
        if Fault.SENSOR_DROPOUT in self.injected:
            position = math.nan
        elif Fault.NOISE_BURST in self.injected:
            spike = self.injected[Fault.NOISE_BURST] or DEFAULT_SPIKE_M
            sign = 1.0 if self._rng.random() < 0.5 else -1.0
            position += sign * spike * (1.0 + float(self._rng.random()))
        i = self.tick % RING
        self._pos[i] = position
        self._cur[i] = r.coil_current_a
        # What the coil was driven with over the tick that ended here: its mean, when a plan
        # came part of the way through (the voltage at the reading alone made the coil's fit see
        # a slower coil: 106 mH for 94 commissioning over TCP on a busy host).
        self._vcm[i] = self._vcm_vs / self._vcm_s if self._vcm_s > 0.0 else self.sim.vcm_voltage_v
        self._vcm_vs = self._vcm_s = 0.0
        self._pzt[i] = self.sim.pzt_voltage_v
        self._status[i] = self._bits()

    # --- frames ------------------------------------------------------------------------------
    def _phase_s(self, now: float) -> float:
        """How far into its current tick the board is (0 in lockstep)."""
        if not self.realtime or self._next_tick is None:
            return 0.0
        return min(max(now - (self._next_tick - TICK_S), 0.0), TICK_S * 0.999)

    def state(self, have_tick: int | None = None, now: float = 0.0) -> bytes:
        """The state payload with the readings after have_tick (None: the newest only)."""
        first = self.tick if have_tick is None else max(have_tick + 1, self.tick - READINGS + 1)
        first = min(max(first, self.tick - RING + 1, 0), self.tick + 1)
        parts = []
        for k in range(first, self.tick + 1):
            i = k % RING
            parts.append(
                pr.READING.pack(
                    float(self._pos[i]),
                    float(self._cur[i]),
                    float(self._vcm[i]),
                    float(self._pzt[i]),
                    int(self._status[i]),
                    int(self._depth[i]),
                )
            )
        flags = pr.FLAG_REALTIME if self.realtime else 0
        if self.sim.pulse_active:
            flags |= pr.FLAG_PULSE_ACTIVE
        plan_left = max(0, self._plan_start + self._plan_count - self.tick - 1)
        head = pr.BoardState(
            self.tick,
            self.tick * TICK_S,
            self._bits(),
            flags,
            self.last_pulse_id,
            self.pulses_fired,
            self.pulses_dropped,
            min(plan_left, 0xFFFF) if self._plan_count else 0,
            round(self._phase_s(now) * 1e6),
        )
        return pr.state_payload(head, b"".join(parts), len(parts))

    def handle(self, frame: pr.Frame, now: float) -> bytes:
        """Act on one request (already CRC-checked) and return its reply frame."""
        self.counters.frames += 1
        kind = frame.msg_type
        if kind in (MsgType.EXCHANGE, MsgType.HEARTBEAT, MsgType.READINGS):
            self._heard_wall = now
        try:
            have = self._act(kind, frame.payload, now)
        except (ValueError, pr.ProtocolError) as exc:
            return pr.encode(MsgType.ERROR | pr.REPLY, frame.seq, str(exc).encode()[:200])
        return pr.encode(kind | pr.REPLY, frame.seq, self.state(have, now))

    def _act(self, kind: int, payload: bytes, now: float) -> int | None:
        """Carry out a request; the newest reading the console has (None: not said)."""
        if kind == MsgType.EXCHANGE:
            plan = pr.parse_plan(payload)
            if plan.advance_ticks > MAX_LOCKSTEP_TICKS:
                raise ValueError(f"advance_ticks {plan.advance_ticks} exceeds {MAX_LOCKSTEP_TICKS}")
            self.counters.exchanges += 1
            self._install(plan)
            if self.realtime:
                self._apply_now(now)
            else:
                self._begin_tick()
                for _ in range(plan.advance_ticks):
                    self.play()
            return plan.have_tick
        if kind == MsgType.READINGS:
            (have,) = pr.READINGS_REQ.unpack(_check_size(pr.READINGS_REQ, payload))
            return int(have)
        if kind == MsgType.CONTROL:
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
            elif op == pr.ControlOp.ZERO_DRIVES:
                self._drives_off()
            else:
                raise ValueError(f"unknown control op {op}")
            return None
        if kind not in (MsgType.HEARTBEAT, MsgType.READ_STATUS):
            raise ValueError(f"unknown message type 0x{kind:02x}")
        return None

    def _apply_now(self, now: float) -> None:
        """A plan that came during a tick takes effect at once, as a DAC written on arrival
        would: the physics runs to this instant on the command in force, then on the new one."""
        phase = self._phase_s(now)
        if phase > self._sub_s:
            self._advance(phase - self._sub_s)
            self._sub_s = phase
        self._begin_tick()

    def _install(self, plan: pr.Plan) -> None:
        if not (math.isfinite(plan.pulse_amplitude_v) and math.isfinite(plan.pulse_width_s)):
            raise ValueError("pulse values must be finite")
        if self._bits() & _DRIVES_OFF:
            return  # amplifiers off: commands ignored
        self._plan_start = plan.start
        self._plan_count = plan.length
        self._plan_tick = self.tick
        np.divide(plan.vcm_counts, pr.VCM_COUNTS_PER_V, out=self._plan_v[: plan.length])
        self._plan_driving = bool(np.any(plan.vcm_counts[: plan.length]))
        if plan.pulse_id > self.last_pulse_id and plan.pulse_amplitude_v > 0.0:
            if not self.params.pzt_edge_s <= plan.pulse_width_s <= 1.0:
                raise ValueError(f"pulse width {plan.pulse_width_s:g} s out of range")
            if self._pulse is None or plan.pulse_id > self._pulse[0]:
                self._pulse = (
                    plan.pulse_id,
                    plan.pulse_tick,
                    float(plan.pulse_amplitude_v),
                    float(plan.pulse_width_s),
                )


def _check_size(layout: struct.Struct, payload: bytes) -> bytes:
    if len(payload) != layout.size:
        raise pr.ProtocolError("payload", f"payload of {len(payload)} bytes, not {layout.size}")
    return payload


def _unpack(layout: struct.Struct, payload: bytes) -> tuple[float, ...]:
    return tuple(layout.unpack(_check_size(layout, payload)))
