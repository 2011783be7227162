"""Commissioning: the experiments that measure a stage, and the fits that turn their readings into
a model of it (see `backend.control.stage_profile` for the profile they fill).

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
            for _ in range(200):
                if direction * reading.coil_current_a < 0.1 * released_a:
                    break
                reading = yield (-direction * limit, 0.0)
                trace.add(reading, -direction * limit)
            break
        reading = yield (0.0, 0.0)
        trace.add(reading, 0.0)
    yield from _until_still(trace)
    return {"trace": trace, "broke_at": broke_at, "direction": direction, "start_n": start_n}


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
    for _ in range(200):
        if direction * (reading.coil_current_a - offset_a) < 0.1 * abs(current_a):
            break
        reading = yield (-direction * limit, 0.0)
        trace.add(reading, -direction * limit)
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


# --- the fits --------------------------------------------------------------------------------
def fit_rest(trace: Trace) -> dict[str, Measured]:
    x, i, _ = trace.arrays()
    if x.size < 50 or not np.all(np.isfinite(x)):
        raise CommissioningError("rest: the sensor gave no steady reading")
    steps = np.abs(np.diff(np.unique(x)))
    quantum = float(np.min(steps)) if steps.size else 0.0  # 0: the reading never changed
    # From the differences of successive readings: a table still relaxing its presliding
    # after the thrust went to zero drifts by micrometres, which is not noise.
    noise = float(np.std(np.diff(x))) / math.sqrt(2.0)
    return {
        "sensor_noise_m": Measured(noise, noise / math.sqrt(2 * x.size), "m"),
        "sensor_resolution_m": Measured(quantum, 0.0, "m"),
        "current_offset_a": Measured(float(np.mean(i)), float(np.std(i)) / math.sqrt(i.size), "A"),
    }


def fit_coil(trace: Trace, offset_a: float, dt_s: float) -> dict[str, Measured]:
    """I[k+1] = a I[k] + b V[k] (the coil, zero-order hold, the table at rest): a = exp(-R dt /
    L), b = (1 - a) / R."""
    x, i, v = trace.arrays()
    i = i - offset_a
    # Held by friction the table gives elastically (presliding, a few um) but does not slide.
    speed = np.abs(x[5:] - x[:-5]) / (5 * dt_s)
    if speed.size and float(np.max(speed)) > MOVING_M_S:
        raise CommissioningError(
            f"coil: the table slid ({float(np.max(speed)) * 1e3:.2f} mm/s) during the coil "
            "steps, under half the thrust it broke away at: the friction is not steady"
        )
    # The voltage the amplifier reported, where the stage reports one: a board on its own clock
    # plays a late command's prediction for as long as the host is late, so the steps' edges
    # came a varying number of ticks after their commands (under load, commissioning over TCP
    # fitted 13.6 ohm for 3.66 from the commands). Else the commands, a fixed delay after.
    applied = np.array(trace.applied_v)
    if applied.size == v.size and np.all(np.isfinite(applied)) and np.any(applied != 0.0):
        v = applied
    # A drive reaches the coil some ticks after the reading it was decided on (the plan's
    # transport; a reported voltage comes with the reading after the tick it drove, delay -1):
    # the voltage is aligned with the current at the delay that fits best. Fitted at no delay,
    # a board's coil read 5.4 ohm and 135 mH for 3.66 ohm and 94 mH.
    # Only over unbroken runs of ticks: across readings lost (a host late beyond what a reply
    # carries) the equation does not hold, and such gaps fitted 4.28 ohm and 62 mH.
    run = trace.runs(dt_s)
    best: tuple[float, int, np.ndarray, np.ndarray, np.ndarray] | None = None
    for delay in range(-1, MAX_DRIVE_DELAY_TICKS + 1):
        # I[k+1] = a I[k] + b V[k - delay], for every k both sides have
        ks = np.arange(max(delay, 0), min(i.size - 1, v.size + delay))
        ks = ks[run[np.minimum(ks, ks - delay)] == run[ks + 1]]
        a_mat = np.column_stack([i[ks], v[ks - delay]])
        y = i[ks + 1]
        coef, _res, rank, _ = np.linalg.lstsq(a_mat, y, rcond=None)
        resid = y - a_mat @ coef
        if rank == 2 and (best is None or float(np.var(resid)) < best[0]):
            best = (float(np.var(resid)), delay, a_mat, coef, resid)
    if best is None:
        raise CommissioningError("coil: no first-order response in the current")
    _var, _delay, a_mat, coef, resid = best
    a, b = float(coef[0]), float(coef[1])
    if not (0.0 < a < 1.0) or b <= 0.0:
        raise CommissioningError(f"coil: no first-order response in the current (a={a:.4g})")
    cov = np.linalg.inv(a_mat.T @ a_mat) * float(np.var(resid))
    r = (1.0 - a) / b
    ell = -r * dt_s / math.log(a)
    sa, sb = math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])
    sr = r * math.hypot(sa / (1.0 - a), sb / b)
    sl = ell * math.hypot(sr / r, sa / (a * abs(math.log(a))))
    return {
        "coil_resistance_ohm": Measured(r, sr, "ohm"),
        "coil_inductance_h": Measured(ell, sl, "H"),
    }


def _windows(x: np.ndarray, i: np.ndarray, dt_s: float, run: np.ndarray) -> list[tuple[float, ...]]:
    """Every window of WINDOW_TICKS sliding one way faster than SLIDING_M_S on each tick:
    (direction, acceleration from the second difference, triangle-weighted current, speed).
    None across readings lost (`run`, Trace.runs), nor next to them."""
    h = WINDOW_TICKS // 2
    span = h * dt_s
    speed = np.gradient(x, dt_s)
    weights = np.array([h - abs(k - h) for k in range(2 * h + 1)], dtype=float) / (h * h)
    out: list[tuple[float, ...]] = []
    for s in range(0, x.size - 2 * h - 1):
        if run[max(s - 1, 0)] != run[s + 2 * h + 1]:
            continue
        seg = speed[s : s + 2 * h + 1]
        d = 1.0 if seg[0] > 0 else -1.0
        if not np.all(d * seg > SLIDING_M_S):
            continue
        acc = (x[s + 2 * h] - 2.0 * x[s + h] + x[s]) / (span * span)
        cur = float(weights @ i[s : s + 2 * h + 1])
        vel = (x[s + 2 * h] - x[s]) / (2.0 * span)
        out.append((d, acc, cur, vel))
    return out


def fit_sliding(
    traces: list[Trace],
    offset_a: float,
    force_constant_n_per_a: float,
    damping_ns_per_m: float,
    dt_s: float,
) -> dict[str, Measured]:
    """The moving mass and the kinetic friction per direction from the force balance over the
    windows of each slide, K_v I - c v = M a + F_c(direction). (The back-EMF is not fitted
    here: at the 10 mm/s a slide reaches it is 1 % of the coil's voltage, below what the
    resistance is known to; the VCM's own identification gives it.)"""
    rows: list[tuple[float, ...]] = []
    for trace in traces:
        x, i, _v = trace.arrays()
        rows += _windows(x, i - offset_a, dt_s, trace.runs(dt_s))
    if len(rows) < 20 or len({r[0] for r in rows}) < 2:
        raise CommissioningError(
            f"sliding: {len(rows)} windows of sliding, too few each way to fit the mass and "
            "the kinetic friction"
        )
    d, acc, cur, vel = np.array(rows).T
    force = force_constant_n_per_a * cur - damping_ns_per_m * vel
    a_mat = np.column_stack([acc, (d > 0).astype(float), -(d < 0).astype(float)])
    coef, _res, _rank, _ = np.linalg.lstsq(a_mat, force, rcond=None)
    resid = force - a_mat @ coef
    dof = max(len(rows) - 3, 1)
    cov = np.linalg.inv(a_mat.T @ a_mat) * float(resid @ resid) / dof
    mass, fwd, bwd = (float(c) for c in coef)
    err = [math.sqrt(max(float(cov[k, k]), 0.0)) for k in range(3)]
    if not (mass > 0 and fwd > 0 and bwd > 0):
        raise CommissioningError(
            f"sliding: the force balance gave mass {mass:.3g} kg, kinetic friction {fwd:.3g} / "
            f"{bwd:.3g} N: not a stage sliding on friction"
        )
    return {
        "total_mass_kg": Measured(mass, err[0], "kg"),
        "kinetic_friction_forward_n": Measured(fwd, err[1], "N"),
        "kinetic_friction_backward_n": Measured(bwd, err[2], "N"),
    }


def fit_breakaway(
    result: dict[str, Any], offset_a: float, force_constant: float
) -> dict[str, Measured]:
    """Static friction: the thrust (measured current) when the table started to slide. Presliding
    stiffness: the force over the displacement on the ramp's first half (elastic there)."""
    x, i, _ = result["trace"].arrays()
    k = result["broke_at"]
    name = "forward" if result["direction"] > 0 else "backward"
    if k < 20:
        raise CommissioningError(f"breakaway {name}: the table slid at once (k={k})")
    # The motion was detected over the 5 ticks before k: the thrust then.
    force = force_constant * (i - offset_a) * result["direction"]
    static = float(np.mean(force[k - 8 : k - 3]))
    out = {
        # At least the current monitor's step (5 mA on the reference stage) as uncertainty.
        f"static_friction_{name}_n": Measured(
            static, max(float(np.std(force[k - 8 : k - 3])), force_constant * 5e-3 / 12**0.5), "N"
        ),
    }
    if result.get("start_n", 0.0) > 0.0:
        return out
    elastic = slice(1, max(int(k * 0.5), 3))
    f, y = force[elastic], result["direction"] * (x[elastic] - x[0])
    a_mat = np.column_stack([y, np.ones_like(y)])
    coef, _r, _rank, _ = np.linalg.lstsq(a_mat, f, rcond=None)
    stiffness = float(coef[0])
    resid = f - a_mat @ coef
    s_err = math.sqrt(float(np.var(resid)) / max(float(np.sum((y - y.mean()) ** 2)), 1e-30))
    if not stiffness > 0:
        raise CommissioningError(f"breakaway {name}: no elastic presliding before the slide")
    out[f"presliding_stiffness_{name}_n_per_m"] = Measured(stiffness, s_err, "N/m")
    return out


def fit_pulses(result: dict[str, Any], resolution_m: float) -> dict[str, Measured]:
    """step = k (V - V0)^1.5: step^(2/3) is linear in V. Steps under two sensor counts are the
    dead zone's and are left out of the fit."""
    name = "forward" if result["direction"] > 0 else "backward"
    amps, steps = [], []
    spreads = []
    for amplitude, s in result["steps"].items():
        arr = np.array(s)
        if np.mean(arr) > 2.0 * resolution_m:
            amps += [amplitude] * arr.size
            steps += list(arr)
            spreads.append(float(np.std(arr) / np.mean(arr)))
    if len(set(amps)) < 2:
        raise CommissioningError(
            f"pulses {name}: the table moved more than two counts at fewer than two amplitudes "
            f"(steps {result['steps']})"
        )
    a = np.array(amps)
    y = np.cbrt(np.clip(np.array(steps), 0.0, None)) ** 2
    a_mat = np.column_stack([a, np.ones_like(a)])
    coef, _r, _rank, _ = np.linalg.lstsq(a_mat, y, rcond=None)
    slope, icpt = float(coef[0]), float(coef[1])
    if slope <= 0:
        raise CommissioningError(f"pulses {name}: the step does not grow with the amplitude")
    resid = y - a_mat @ coef
    cov = np.linalg.inv(a_mat.T @ a_mat) * float(np.var(resid)) * a.size / max(a.size - 2, 1)
    gain = slope**1.5
    v0 = -icpt / slope
    gain_err = 1.5 * gain * math.sqrt(cov[0, 0]) / slope
    v0_err = math.hypot(math.sqrt(cov[1, 1]) / slope, icpt * math.sqrt(cov[0, 0]) / slope**2)
    return {
        f"pzt_step_gain_{name}_m": Measured(gain, gain_err, "m/V^1.5"),
        f"pzt_threshold_{name}_v": Measured(v0, v0_err, "V"),
        f"pzt_step_spread_{name}": Measured(
            float(np.mean(spreads)), 0.0, "(std of repeated steps over their mean)"
        ),
    }


# The largest relative uncertainty a fit may have and still be used: beyond it the experiment
# did not show the quantity (too little motion, too few samples) and commissioning stops.
MAX_RELATIVE_UNCERTAINTY = {
    "coil_resistance_ohm": 0.1,
    "coil_inductance_h": 0.1,
    "total_mass_kg": 0.1,
    "kinetic_friction_forward_n": 0.1,
    "kinetic_friction_backward_n": 0.1,
    "static_friction_forward_n": 0.1,
    "static_friction_backward_n": 0.1,
    "presliding_stiffness_forward_n_per_m": 0.2,
    "presliding_stiffness_backward_n_per_m": 0.2,
    "pzt_step_gain_forward_m": 0.5,
    "pzt_step_gain_backward_m": 0.5,
}


def fit_problem(values: dict[str, Measured]) -> str | None:
    """The first measured fit too uncertain to use, in words; None if every one will do."""
    for key, limit in MAX_RELATIVE_UNCERTAINTY.items():
        m = values.get(key)
        if m is None or m.source != "measured":
            continue
        relative = m.uncertainty / abs(m.value) if m.value else math.inf
        if not relative <= limit:
            return (
                f"{key}: {m.value:.4g} +/- {m.uncertainty:.2g} {m.unit} is a poor fit "
                f"({100 * relative:.0f} % uncertain, at most {100 * limit:.0f} % is used)"
            )
    return None


def check_fits(values: dict[str, Measured]) -> None:
    """CommissioningError naming the first fit too uncertain to use."""
    problem = fit_problem(values)
    if problem is not None:
        raise CommissioningError(problem)
