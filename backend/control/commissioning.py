"""Commissioning's experiments: what measures a stage (`backend.control.fits` turns their
readings into a model of it; `backend.control.stage_profile` is the profile they fill).

Like a controller, an experiment sees only what the hardware gives (the quantized reading, the
measured coil current) and its own commands. Each is a generator: sent one `StageReading` per
tick, it yields the drive for the next tick, `(vcm_voltage_v, pulse_amplitude_v)`, and returns
its measurements. The driver (`backend.runtime.commission`) runs them in order, checks the soft
limits and the faults on every tick, and zeroes the drives at the end or on any stop.

The sequence, from the middle of the soft range, at most about 20 s of stage time:
1. **rest**: drives at zero: sensor noise and quantisation, the current monitor's offset;
2. **breakaway**: a slow thrust ramp each way until the table slides: static friction per
   direction (from the measured current), presliding stiffness (force over the elastic
   displacement before it); after breakaway the thrust is held, then released, so the table
   slides and brakes: the windows of that slide give the kinetic friction per direction and the
   moving mass (force balance, the acceleration from second differences of the readings). The
   force balance has the force constant in it (K_v I = M a + F): it comes from the VCM's own
   identification on its bench, else the nominal one; a force constant off by some percent
   scales mass and friction alike, and the currents the controller then commands stay right;
3. **coil**: voltage steps with the table held by friction (below half its static friction):
   resistance and inductance from the current's response (I[k+1] = a I[k] + b V[k - d], at the
   drive's delay d that fits best: a board plays a plan a tick or two late);
4. **pulses**: PZT pulses of rising amplitude under the precision law's hold thrust, each way:
   the step per pulse, fitted as step = k (V - V0)^1.5 (the IFC's model), its dead zone V0 and
   spread.
A fit that does not hold (too few samples, a negative resistance, a step that does not grow with
amplitude) raises `CommissioningError` naming it; nothing is changed then.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from backend.control.model import NominalModel

Drive = tuple[float, float]  # (VCM voltage, PZT pulse amplitude) for the next tick
Experiment = Generator[Drive, Any, dict[str, Any]]

REST_TICKS = 300
RAMP_N_PER_S = 2.0  # the breakaway ramp's thrust rate (slow: the coil's lag is 13 mA)
# After breakaway the thrust is held until the table has slid SLIDE_M (at most SLIDE_HOLD_TICKS),
# then released to decay with the coil's L/R: the table slides on and brakes, 60-90 um in all,
# and the slide shows the mass (accelerating and braking). Driving the current down with a
# reverse voltage shortened the slide but biased the mass low by up to 8 %.
SLIDE_HOLD_TICKS = 30
SLIDE_M = 10e-6
MOVING_M_S = 0.5e-3  # faster than presliding can creep under the ramp (under 1 um/s)
WINDOW_TICKS = 9  # the windows of the force balance (as the controller's online learning)
SLIDING_M_S = 2.5e-3  # past the Stribeck region (its 1 mm/s), where friction is Coulomb
PULSE_AMPLITUDES_V = (10.0, 20.0, 40.0, 80.0, 120.0)
PULSE_REPEATS = 3
# A pulse series whose fit is too uncertain is followed by more, each at these fractions of the
# stack's full amplitude (a short or soft stack steps by a few counts below 80 V), the steps of
# every series fitted together; after PULSE_SERIES the step law keeps its nominal value.
PULSE_MORE_FRACTIONS = (0.3, 0.45, 0.6, 0.75, 0.9, 1.0)
PULSE_SERIES = 3
PULSE_WIDTH_S = 2e-3
# A repeat of a pulse whose readings show the board played a plan beyond the experiment's held
# drive (a host late more than HOLD_TICKS) is measured again, at most this many times.
PULSE_ATTEMPTS = 6
# How many ticks of a plan carry an experiment's drive (a board plays it a tick or two late);
# beyond, zeros: a host that stops answering leaves the coil unpowered, not ramping.
HOLD_TICKS = 3
MAX_DRIVE_DELAY_TICKS = 4  # a board's drive may lag the reading it answers by this many ticks
MARGIN_M = 20e-6  # an experiment stops this far inside a soft limit
BACK_M = 10e-6  # a table released springs back its presliding (a few um): not a runaway
# While the breakaway shots' slides give too few windows to fit the mass and the kinetic
# friction (a heavy table on a weak coil, or static friction barely above kinetic, accelerates
# slowly at its breakaway thrust), slides of their own follow, a pair at a time: a step of
# SLIDE_OVER_STATIC times the static friction measured (at most SLIDE_DRIVE_FRACTION of the
# drive limit) until the table has gone SLIDE_DISTANCE_M, then released to brake.
COIL_SERIES = 3  # coil steps, while their fit is too uncertain, at most this many series
SLIDE_OVER_STATIC = 1.4
SLIDE_DRIVE_FRACTION = 0.95
SLIDE_DISTANCE_M = 100e-6
SLIDE_SPEED_M_S = 6e-3
SLIDE_MAX_TICKS = 500
SLIDE_PAIRS = 4
# A slide's thrust must be above the breakaway thrust measured by this factor, or the slide
# would not start: a coil that cannot give that within SLIDE_DRIVE_FRACTION of the drive limit
# is refused with both figures. (The thrust at which a ramp sets the table moving is above the
# static friction by the bristles' damping at that speed: 1.4 times it on a heavy table.)
SLIDE_MIN_OVER_STATIC = 1.02
EXPERIMENTS = ("rest", "breakaway", "coil", "pulses", "slide")
# The room an experiment needs toward the soft limit it goes to: a breakaway's slide is 60-90
# um (and a table sliding at the margin cannot be braked in 20 um: the coil's current lags by
# L/R, 26 ms; one started 45 um from the limit ran to the sensor's end); 15 pulses of up to
# 2 um.
ROOM_M = {"breakaway": 150e-6, "pulses": 50e-6, "slide": 150e-6}


class CommissioningError(RuntimeError):
    """A measurement that could not be made or fitted; the message names it."""


@dataclass(frozen=True, slots=True)
class Measured:
    value: float
    uncertainty: float  # one standard error (or the spread, where it says so)
    unit: str
    # "measured"; or "nominal": the experiment could not show it within its budget, and the
    # controller keeps the nominal model's value (reason says why).
    source: str = "measured"
    reason: str = ""

    def as_dict(self) -> dict[str, float | str]:
        """As the profile, the API and the CLI's JSON spell it."""
        out: dict[str, float | str] = {
            "value": self.value,
            "uncertainty": self.uncertainty,
            "unit": self.unit,
            "source": self.source,
        }
        if self.reason:
            out["reason"] = self.reason
        return out


@dataclass(slots=True)
class Trace:
    """What one experiment saw: per tick the reading, the current and the drive it gave."""

    position_m: list[float] = field(default_factory=list)
    current_a: list[float] = field(default_factory=list)
    vcm_v: list[float] = field(default_factory=list)
    # What the amplifier output when the reading was taken, as the stage reports it: the
    # drive of the tick before, whenever it really arrived (a board on its own clock plays its
    # plan's prediction for a tick whose command came late).
    applied_v: list[float] = field(default_factory=list)
    # The stage's clock at each reading: a host late for longer than a board's reply carries
    # (64 readings) lost the readings in between, and the trace jumps over them.
    time_s: list[float] = field(default_factory=list)

    def add(self, reading: Any, vcm_v: float) -> None:
        self.time_s.append(float(reading.time_s))
        self.position_m.append(float(reading.position_m))
        self.current_a.append(float(reading.coil_current_a))
        self.vcm_v.append(vcm_v)
        self.applied_v.append(float(reading.vcm_voltage_v))

    @classmethod
    def joined(cls, traces: list[Trace]) -> Trace:
        """One trace of several experiments, one after another (runs() breaks it where the
        stage's clock jumped between them)."""
        out = cls()
        for t in traces:
            out.position_m += t.position_m
            out.current_a += t.current_a
            out.vcm_v += t.vcm_v
            out.applied_v += t.applied_v
            out.time_s += t.time_s
        return out

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.position_m), np.array(self.current_a), np.array(self.vcm_v)

    def runs(self, dt_s: float) -> np.ndarray:
        """Per reading, the number of the unbroken run of ticks it belongs to: a new run after
        each reading lost. Without times (a trace built by hand), one run."""
        t = np.array(self.time_s)
        if t.size != len(self.position_m):
            return np.zeros(len(self.position_m), dtype=int)
        return np.concatenate(([0], np.cumsum(np.diff(t) > 1.5 * dt_s)))


# --- the experiments ------------------------------------------------------------------------
def rest(ticks: int = REST_TICKS) -> Experiment:
    trace = Trace()
    for _ in range(ticks):
        reading = yield (0.0, 0.0)
        trace.add(reading, 0.0)
    return {"trace": trace}


def breakaway(
    model: NominalModel,
    direction: float,
    dt_s: float,
    start_n: float = 0.0,
    force_constant_n_per_a: float = 0.0,
) -> Experiment:
    """Ramp the thrust (in volts, quasi-statically V = R I) from `start_n` until the table
    slides; hold it SLIDE_HOLD_TICKS; release; wait until it has stood still for 30 ms. (A
    repeat starts part of the way up: only a ramp from zero shows the presliding stiffness.)
    `force_constant_n_per_a`: the coil's as measured (0: the model's), for a refusal's text."""
    kv = force_constant_n_per_a or model.force_constant_n_per_a
    volts_per_n = model.resistance_ohm / model.force_constant_n_per_a
    limit = model.vcm_voltage_limit_v
    trace = Trace()
    reading = yield (0.0, 0.0)
    trace.add(reading, 0.0)
    x0 = reading.position_m
    rate_v = direction * RAMP_N_PER_S * dt_s * volts_per_n
    v = direction * start_n * volts_per_n
    broke_at = -1
    at_limit = 0
    k = 0
    while broke_at < 0:
        v = min(max(v + rate_v, -limit), limit)
        reading = yield (v, 0.0)
        trace.add(reading, v)
        k += 1
        xs = trace.position_m
        if k > 5 and direction * (xs[-1] - xs[-6]) / (5 * dt_s) > MOVING_M_S:
            broke_at = k
        at_limit = at_limit + 1 if abs(v) >= limit else 0
        if at_limit > 1000:
            amps = abs(reading.coil_current_a)
            raise CommissioningError(
                f"breakaway {'forward' if direction > 0 else 'backward'}: the table did not "
                f"move at the amplifier's limit ({limit:g} V, {amps:.3g} A in the coil: about "
                f"{amps * kv:.2f} N at {kv:.3g} N/A) for 1 s: its static friction is more than "
                "the coil can give, or the guide is jammed"
            )
        if direction * (reading.position_m - x0) > 50e-6:  # crept that far: not presliding
            raise CommissioningError(
                f"breakaway {'forward' if direction > 0 else 'backward'}: the table crept "
                f"{abs(reading.position_m - x0) * 1e6:.0f} um without sliding"
            )
    x_broke = reading.position_m
    for _ in range(SLIDE_HOLD_TICKS):
        if direction * (reading.position_m - x_broke) > SLIDE_M:
            break
        reading = yield (v, 0.0)
        trace.add(reading, v)
    # Released, the table slides on while the coil's current decays with its L/R: those ticks
    # are the sliding windows the mass and kinetic friction are fitted from (60-65 um at up to
    # 4.9 mm/s on the reference stage). But a slow coil pushes on past the kinetic friction:
    # on a light table with static friction 1.29 times kinetic and a 54 ms coil, a shot slid
    # 352 um (from 0 um, into the soft limit the next shot went to). Faster than
    # SLIDE_SPEED_M_S, or past SLIDE_DISTANCE_M, it is braked as a slide is: the drive limit
    # the other way until the current is down to a tenth of the release's.
    released_a = abs(reading.coil_current_a)
    for k in range(1, 1000):
        xs = trace.position_m
        if k > 5 and direction * (xs[-1] - xs[-6]) / (5 * dt_s) < MOVING_M_S:
            break
        fast = direction * (xs[-1] - xs[-3]) > 2 * SLIDE_SPEED_M_S * dt_s  # 12 um: no noise
        if fast or direction * (reading.position_m - x_broke) > SLIDE_DISTANCE_M:
            yield from _brake(trace, reading, direction, limit, 0.1 * released_a)
            break
        reading = yield (0.0, 0.0)
        trace.add(reading, 0.0)
    yield from _until_still(trace)
    return {"trace": trace, "broke_at": broke_at, "direction": direction, "start_n": start_n}


def _brake(
    trace: Trace,
    reading: Any,
    direction: float,
    limit_v: float,
    below_a: float,
    offset_a: float = 0.0,
) -> Generator[Drive, Any, None]:
    """The drive limit the other way until the coil's current (less the monitor's offset) has
    fallen under `below_a` (at most 200 ticks): released with its L/R alone, a slow coil keeps
    pushing the table on."""
    for _ in range(200):
        if direction * (reading.coil_current_a - offset_a) < below_a:
            return
        reading = yield (-direction * limit_v, 0.0)
        trace.add(reading, -direction * limit_v)


def _until_still(trace: Trace) -> Generator[Drive, Any, None]:
    """Drives at zero until the table has stood still (within 20 nm a tick) for 30 ms."""
    still = 0
    while still < 30:
        reading = yield (0.0, 0.0)
        trace.add(reading, 0.0)
        xs = trace.position_m
        still = still + 1 if abs(xs[-1] - xs[-2]) < 20e-9 else 0


def slide(
    model: NominalModel,
    direction: float,
    dt_s: float,
    volts: float,
    offset_a: float,
    current_a: float,
) -> Experiment:
    """A step of `volts` toward `direction` until the table slides faster than SLIDE_SPEED_M_S
    or has gone SLIDE_DISTANCE_M (at most SLIDE_MAX_TICKS); then the drive limit the other way
    until the coil's current (less the monitor's offset) has fallen under a tenth of
    `current_a`, the current the step drives: released with its L/R alone, a coil of 60 ms
    would push the table on for hundreds of micrometres. Then wait until it stands still."""
    limit = model.vcm_voltage_limit_v
    v = direction * min(abs(volts), limit)
    trace = Trace()
    reading = yield (0.0, 0.0)
    trace.add(reading, 0.0)
    x0 = reading.position_m
    for k in range(SLIDE_MAX_TICKS):
        reading = yield (v, 0.0)
        trace.add(reading, v)
        xs = trace.position_m
        fast = k > 5 and direction * (xs[-1] - xs[-6]) > 5 * SLIDE_SPEED_M_S * dt_s
        if fast or direction * (reading.position_m - x0) > SLIDE_DISTANCE_M:
            break
    yield from _brake(trace, reading, direction, limit, 0.1 * abs(current_a), offset_a)
    yield from _until_still(trace)
    return {"trace": trace, "direction": direction}


def coil_steps(volts: float, ticks: int = 120) -> Experiment:
    """+volts, 0, -volts, 0, each `ticks` long: the table held by friction throughout."""
    trace = Trace()
    for v in (volts, 0.0, -volts, 0.0):
        for _ in range(ticks):
            reading = yield (v, 0.0)
            trace.add(reading, v)
    return {"trace": trace}


def pulses(
    hold_v: float, direction: float, amplitudes: tuple[float, ...] = PULSE_AMPLITUDES_V
) -> Experiment:  # (hold_v, direction, *amplitudes) as experiment() takes them
    """Under a hold thrust toward `direction`, PZT pulses of rising amplitude, PULSE_REPEATS of
    each: the reading averaged over 10 ms before and after each (20 ms after it fired)."""
    v = direction * abs(hold_v)
    steps: dict[float, list[float]] = {a: [] for a in amplitudes}
    for _ in range(40):  # the thrust settles, the table takes up its presliding
        yield (v, 0.0)
    for amplitude in amplitudes:
        for _ in range(PULSE_REPEATS):
            for _attempt in range(PULSE_ATTEMPTS):
                step, held = yield from _pulse_step(v, amplitude)
                if held:
                    break
            else:
                raise CommissioningError(
                    f"pulses: {PULSE_ATTEMPTS} times in a row the board played a plan more "
                    f"than {HOLD_TICKS} ticks old while a {amplitude:g} V pulse was measured "
                    "(the hold thrust dropped): the host or the link is too slow for it"
                )
            steps[amplitude].append(direction * step)
    for _ in range(20):
        yield (0.0, 0.0)
    return {"steps": steps, "direction": direction}


def _pulse_step(v: float, amplitude: float) -> Generator[Drive, Any, tuple[float, bool]]:
    """One pulse under the thrust v: the step (the reading's mean over 10 ticks after it, less
    over 10 before), and whether every tick of it played the experiment's drive (a late host's
    board ran past the plan's held ticks onto zeros, and the table gave back its presliding)."""
    held = True
    before = 0.0
    for _ in range(10):
        reading = yield (v, 0.0)
        before += reading.position_m / 10
        held = held and reading.plan_depth < HOLD_TICKS
    reading = yield (v, amplitude)
    held = held and reading.plan_depth < HOLD_TICKS
    for _ in range(20):
        reading = yield (v, 0.0)
        held = held and reading.plan_depth < HOLD_TICKS
    after = 0.0
    for _ in range(10):
        reading = yield (v, 0.0)
        after += reading.position_m / 10
        held = held and reading.plan_depth < HOLD_TICKS
    return after - before, held


def experiment(kind: str, model: NominalModel, dt_s: float, args: tuple[float, ...]) -> Experiment:
    """One experiment by name, as the sequence asks a stage (in lockstep or a live loop) for it:
    rest (), breakaway (direction, start_n[, force constant]), coil (volts), pulses (hold_v,
    direction),
    slide (direction, volts, offset_a, current_a)."""
    if kind == "rest":
        return rest()
    if kind == "breakaway":
        return breakaway(model, args[0], dt_s, args[1], args[2] if len(args) > 2 else 0.0)
    if kind == "coil":
        return coil_steps(args[0])
    if kind == "pulses":
        return pulses(args[0], args[1], tuple(args[2:]) or PULSE_AMPLITUDES_V)
    if kind == "slide":
        return slide(model, args[0], dt_s, args[1], args[2], args[3])
    raise ValueError(f"unknown experiment {kind!r}; one of {', '.join(EXPERIMENTS)}")


def lacks_room(
    kind: str, args: tuple[float, ...], position_m: float, soft_min_m: float, soft_max_m: float
) -> str | None:
    """Why this experiment may not start here (too near the soft limit it goes toward)."""
    room = ROOM_M.get(kind)
    if room is None or not args:
        return None
    direction = args[0] if kind in ("breakaway", "slide") else args[1] if len(args) > 1 else 1.0
    left = soft_max_m - position_m if direction > 0 else position_m - soft_min_m
    if left < room:
        way = "forward" if direction > 0 else "backward"
        return (
            f"{kind} {way} needs {room * 1e6:.0f} um of room toward the soft limit; "
            f"{left * 1e6:.1f} um left"
        )
    return None


def beyond(position_m: float, started_m: float, soft_min_m: float, soft_max_m: float) -> str | None:
    """Why an experiment must stop at this reading, or None: past a soft limit, or within
    MARGIN_M of one while going toward it (an experiment that starts near one moves away)."""
    x, x0 = position_m, started_m
    if not math.isfinite(x):
        return "no reading"
    near_low = x < soft_min_m + MARGIN_M and x < x0 - BACK_M
    near_high = x > soft_max_m - MARGIN_M and x > x0 + BACK_M
    if near_low or near_high or not soft_min_m <= x <= soft_max_m:
        return f"the table reached {x * 1e6:.1f} um, at a soft limit"
    return None
