"""`piezo-console bench limit`: the least time a move can take on this stage, beside the time the
default controller takes.

The bound of a move is the sum of two parts, each a lower bound on the stage's model:

- **The rough phase**, a minimum-time problem solved exactly on the 1 ms grid the drive is
  updated on. Shaft and table move as one body (the PZT's spring is stiff: its resonance is
  above 4 kHz) under the coil's thrust, the VCM's damping and dry friction:
  `L dI/dt = V - R I - K_m v`, `M dv/dt = K_v I - c v - f`, with `|V|` at most the drive's
  limit, held over each 1 ms tick, and `|I|` at most the amplifier's limit. The table breaks away
  once the thrust reaches the static friction: the coil is driven at the full voltage from the
  current it holds at the move's start until then (a closed form). From breakaway on, the
  friction `f` may take any value between the Coulomb and the static friction at each tick (so
  the bound holds for any Stribeck curve between them); the table never moves backward; and at
  the end of the last tick it is at rest, with a thrust the static friction holds, within a
  PZT pulse's largest step of the target, short of it or past it. The states at the tick
  boundaries are linear in the voltages and frictions, so whether N ticks suffice is a linear
  program; the least N is found by bisection.
- **The precision phase**: one PZT pulse, fired the moment the table comes to rest, at full
  amplitude under the hold thrust; the least time from firing it to the sample after which the
  table stays within half a sensor count of where it rests. It and the pulse's largest step
  each way are measured on the simulated stage.

Not counted (each only lengthens a real move): the time to see that the table stopped, more
than one pulse, the sensor's noise, and the settle criterion's requirement that the reading stay
within tolerance. A move shorter than a pulse's reach costs the precision part alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import expm
from scipy.optimize import linprog

from backend.control.model import NominalModel
from backend.control.tunings import HYBRID
from backend.hardware.sim_stage import Plant, SimulatedStage
from backend.hardware.stage import TICK_S, DrivePlan
from backend.scenario.runner import RunResult, paper_targets, random_targets, run_moves, warm_up

MAX_TICKS = 2000  # no move on a drivable stage needs 2 s at the drive's limit
HALF_COUNT = 0.5  # of the sensor's resolution: a move shorter than this is done
PULSE_HOLD_S = 0.1  # the hold thrust's current settles this long before the test pulse
PULSE_WATCH_S = 0.06  # and the table is watched this long after it
AMPLITUDES = (0.2, 0.4, 1.0)  # test pulses, of the full amplitude (the reach: the last)
# After a pulse the table rings on the PZT and the friction's bristles for about 10 ms, then
# creeps under the hold thrust (a few nm in 10 ms): at rest means within +/- one count of a
# point for this long.
BAND_S = 0.02


@dataclass(frozen=True, slots=True)
class Pulse:
    """A full-amplitude pulse under the hold thrust, one way: how far it moves the table and
    how soon after it fires the table rests (to half a sensor count)."""

    step_m: float
    settle_s: float


def pulse_figures(plant: Plant, hold_thrust_n: float, width_s: float) -> dict[int, Pulse]:
    """The largest pulse's step each way (+1 forward, -1 backward) on the simulated stage
    without sensor noise, and the least time after firing a pulse (of any of AMPLITUDES) from
    which the table stays within the tolerance of one point for the next BAND_S."""
    out: dict[int, Pulse] = {}
    full = plant.pzt_dac_range_v * plant.pzt_amplifier_gain
    band_m = 2.0 * plant.sensor_resolution_m  # +/- one count around the point
    for way in (1, -1):
        steps, settles = [], []
        for fraction in AMPLITUDES:
            path = _pulse_path(plant, way * hold_thrust_n, fraction * full, width_s)
            steps.append(way * (path[-1] - path[0]))
            x = path[1:]  # the samples 1, 2, ... ticks after the pulse fired
            n = round(BAND_S / TICK_S)
            for i in range(len(x) - n):
                if np.ptp(x[i : i + n]) <= band_m:
                    settles.append((i + 1) * TICK_S)
                    break
        out[way] = Pulse(step_m=steps[-1], settle_s=min(settles, default=math.inf))
    return out


def _pulse_path(plant: Plant, thrust_n: float, amplitude_v: float, width_s: float) -> np.ndarray:
    """The table's true position before a pulse and at each sample after it fires."""
    middle = 0.5 * (plant.sensor_min_m + plant.sensor_max_m)
    stage = SimulatedStage(plant.replace(sensor_noise_m=0.0), initial_position_m=middle)
    plan = DrivePlan()
    plan.vcm_v[0] = thrust_n * plant.coil_resistance_ohm / plant.force_constant_n_per_a
    for _ in range(round(PULSE_HOLD_S / TICK_S)):
        stage.send(plan)
        stage.advance()
    path = [stage.true_position_m]
    plan.pulse_amplitude_v, plan.pulse_width_s = amplitude_v, width_s
    stage.send(plan)  # fires at the start of the next tick
    plan.pulse_amplitude_v = 0.0
    for _ in range(round(PULSE_WATCH_S / TICK_S)):
        stage.advance()
        stage.send(plan)
        path.append(stage.true_position_m)
    return np.array(path)


def breakaway_s(model: NominalModel, current_a: float) -> float:
    """From rest with this current (in the move's direction), the coil at full voltage: how
    long until the thrust reaches the static friction."""
    needed = model.static_friction_n / model.force_constant_n_per_a
    if current_a >= needed:
        return 0.0
    final = model.vcm_voltage_limit_v / model.resistance_ohm
    if final <= needed:
        return math.inf  # the coil cannot break the table away at all
    return model.coil_time_constant_s * math.log((final - current_a) / (final - needed))


class RoughBound:
    """The rough phase's least time on a model (see the module's docstring): the ZOH
    discretisation of the rigid body and the coil, and a feasibility LP per tick count."""

    # The LP's unknowns scaled to order one: states in um, mm/s and A, frictions in N.
    _SCALE = np.array([1e6, 1e3, 1.0])

    def __init__(self, model: NominalModel, current_limit_a: float, dt_s: float = TICK_S) -> None:
        m = model
        a = np.array(
            [
                [0.0, 1.0, 0.0],
                [
                    0.0,
                    -m.damping_ns_per_m / m.total_mass_kg,
                    m.force_constant_n_per_a / m.total_mass_kg,
                ],
                [0.0, -m.back_emf_vs_per_m / m.inductance_h, -m.resistance_ohm / m.inductance_h],
            ]
        )
        b = np.array([[0.0, 0.0], [0.0, -1.0 / m.total_mass_kg], [1.0 / m.inductance_h, 0.0]])
        aug = np.zeros((5, 5))  # zero-order hold: the inputs held over each tick
        aug[:3, :3], aug[:3, 3:] = a, b
        held = expm(aug * dt_s)
        self._ad, self._bd = held[:3, :3], held[:3, 3:]
        self.model = m
        self.dt_s = dt_s
        self.current_limit_a = current_limit_a

    def feasible(self, ticks: int, distance_m: float, short_m: float, past_m: float) -> bool:
        """Can the table, broken away at the origin, be at rest within [distance - short,
        distance + past] after `ticks` ticks?"""
        m = self.model
        friction = (m.coulomb_friction_n, m.static_friction_n)
        return self._solve(ticks, distance_m, short_m, past_m, friction) is not None

    def drive(
        self, ticks: int, distance_m: float, short_m: float, past_m: float
    ) -> np.ndarray | None:
        """A drive (V per tick from breakaway) that does it where the friction is the Coulomb
        friction throughout, or None if there is none."""
        f = self.model.coulomb_friction_n
        return self._solve(ticks, distance_m, short_m, past_m, (f, f))

    def _solve(
        self,
        ticks: int,
        distance_m: float,
        short_m: float,
        past_m: float,
        friction_n: tuple[float, float],
    ) -> np.ndarray | None:
        m, n = self.model, ticks
        scale = self._SCALE
        start = np.array([0.0, 0.0, m.static_friction_n / m.force_constant_n_per_a])
        const = start.copy()
        gain = np.zeros((3, 2 * n))  # the state as const + gain @ (voltages, frictions)
        upper: list[np.ndarray] = []
        bound: list[float] = []
        for k in range(n):
            const = self._ad @ const
            gain = self._ad @ gain
            gain[:, k] += self._bd[:, 0]
            gain[:, n + k] += self._bd[:, 1]
            if k < n - 1:
                upper.append(-gain[1] * scale[1])  # never backward: v >= 0
                bound.append(const[1] * scale[1])
                for sign in (1.0, -1.0):  # the amplifier's current limit
                    upper.append(sign * gain[2])
                    bound.append(self.current_limit_a - sign * const[2])
        hold = m.static_friction_n / m.force_constant_n_per_a
        for sign in (1.0, -1.0):
            upper.append(sign * gain[2])  # at rest, held by the static friction
            bound.append(hold - sign * const[2])
        upper.append(gain[0] * scale[0])
        bound.append((distance_m + past_m - const[0]) * scale[0])
        upper.append(-gain[0] * scale[0])
        bound.append((const[0] - distance_m + short_m) * scale[0])
        v_max = m.vcm_voltage_limit_v
        result = linprog(
            np.zeros(2 * n),
            A_ub=np.array(upper),
            b_ub=np.array(bound),
            A_eq=(gain[1] * scale[1])[None, :],
            b_eq=np.array([-const[1] * scale[1]]),
            bounds=[(-v_max, v_max)] * n + [friction_n] * n,
            method="highs",
        )
        return result.x[:n] if result.status == 0 else None

    def ticks(self, distance_m: float, short_m: float, past_m: float) -> int:
        """The least tick count from breakaway to rest within the window around the target."""
        if distance_m <= short_m:
            return 0
        lo, hi = 0, 8
        while not self.feasible(hi, distance_m, short_m, past_m):
            lo, hi = hi, hi * 2
            if hi > MAX_TICKS:
                raise ValueError(f"no move of {distance_m * 1e6:.3f} um within {MAX_TICKS} ticks")
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self.feasible(mid, distance_m, short_m, past_m):
                hi = mid
            else:
                lo = mid
        return hi


def move_bound(
    rough: RoughBound, pulses: dict[int, Pulse], distance_m: float, current_a: float
) -> dict[str, float]:
    """The bound of one move from rest (distance signed, the coil's current at its start)."""
    way = 1 if distance_m >= 0.0 else -1
    d = abs(distance_m)
    short, past = pulses[way].step_m, pulses[-way].step_m
    if d <= rough.model.sensor_resolution_m * HALF_COUNT:
        return {"rough_s": 0.0, "precision_s": 0.0, "bound_s": 0.0}
    if d <= short:
        rough_s = 0.0
    else:
        rough_s = breakaway_s(rough.model, way * current_a) + rough.ticks(d, short, past) * (
            rough.dt_s
        )
    precision = min(pulses[1].settle_s, pulses[-1].settle_s)
    return {"rough_s": rough_s, "precision_s": precision, "bound_s": rough_s + precision}


def _moves(
    run: RunResult, windows_s: list[float], rough: RoughBound, pulses: dict[int, Pulse]
) -> list[dict[str, Any]]:
    """Each move of a run: its bound from where it started (the true position, the coil's
    current at its first sample), beside the controller's settle time."""
    current = run.telemetry.columns["coil_current_a"]
    firsts = np.cumsum([0] + [round(w / TICK_S) for w in windows_s[:-1]])
    out = []
    for move, first in zip(run.moves, firsts, strict=True):
        distance_m = (move.target_um - move.start_um) * 1e-6
        bound = move_bound(rough, pulses, distance_m, float(current[first]))
        settle = move.settle_s
        out.append(
            {
                "start_um": round(move.start_um, 3),
                "target_um": round(move.target_um, 3),
                **bound,
                "settle_s": settle,
                "ratio": settle / bound["bound_s"]
                if settle is not None and bound["bound_s"] > 0.0
                else None,
            }
        )
    return out


def _quantile(values: np.ndarray, percent: float) -> float | None:
    """An order statistic, not interpolated (so that unsettled moves' inf stays inf)."""
    if not values.size:
        return None
    return float(np.percentile(values, percent, method="inverted_cdf"))


def _summary(moves: list[dict[str, Any]]) -> dict[str, Any]:
    ratios = [m["ratio"] for m in moves if m["ratio"] is not None]
    unsettled = sum(m["settle_s"] is None for m in moves)
    # A move the controller never settled counts as infinitely far from its bound.
    padded = np.array(ratios + [math.inf] * unsettled)
    return {
        "moves": len(moves),
        "not_settled": unsettled,
        "median_bound_s": float(np.median([m["bound_s"] for m in moves])),
        "median_settle_s": float(np.median([m["settle_s"] for m in moves if m["settle_s"]]))
        if ratios
        else None,
        "median_ratio": _quantile(padded, 50),
        "p95_ratio": _quantile(padded, 95),
        "best_ratio": float(np.min(padded)) if padded.size else None,
    }


def run_limit(
    plant: Plant | None = None,
    model: NominalModel | None = None,
    random_count: int = 200,
    seed: int = 1,
    controller: str = "hybrid",
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The bound of the paper's two moves and of `random_count` seeded random moves, on the
    stage's model (a profile's, else the plant's own parameters), beside the default
    controller's settle times on the plant (built on the profile's model, else the nominal)."""
    say = progress or (lambda _: None)
    plant = plant or Plant.reference()
    bound_model = model or NominalModel.from_params(plant)
    warm_up(plant)
    say("the largest PZT pulse's step each way")
    hold_n = HYBRID.ifc.hold_thrust_fraction * bound_model.coulomb_friction_n
    pulses = pulse_figures(plant, hold_n, HYBRID.ifc.pulse_width_s)
    rough = RoughBound(bound_model, plant.vcm_current_limit_a)
    say(f"the paper scenario, {controller}")
    targets, windows = paper_targets()
    paper = run_moves(controller, targets, windows, params=plant, seed=0, model=model)
    say(f"{random_count} random moves (seed {seed}), {controller}, and their bounds")
    rnd_targets = random_targets(random_count, seed)
    rnd_windows = [1.5] * random_count
    rnd = run_moves(
        controller, rnd_targets, rnd_windows, params=plant, seed=seed, start_m=250e-6, model=model
    )
    random_moves = _moves(rnd, rnd_windows, rough, pulses)
    return {
        "controller": controller,
        "model": "profile" if model is not None else "plant",
        "pulse": {
            "forward_step_um": pulses[1].step_m * 1e6,
            "backward_step_um": pulses[-1].step_m * 1e6,
            "forward_settle_s": pulses[1].settle_s,
            "backward_settle_s": pulses[-1].settle_s,
        },
        "paper": _moves(paper, windows, rough, pulses),
        "random": {**_summary(random_moves), "seed": seed, "each": random_moves},
    }


def format_table(r: dict[str, Any]) -> str:
    def s(v: float | None) -> str:
        return f"{v:.3f} s" if v is not None else "never"

    def x(v: float | None) -> str:
        return f"{v:.2f}x" if v is not None and math.isfinite(v) else "-"

    p = r["pulse"]
    lines = [
        f"bound on the {'profile' if r['model'] == 'profile' else 'plant'}'s model; the PZT's "
        f"largest step {p['forward_step_um']:.2f} um forward, {p['backward_step_um']:.2f} um "
        f"backward, at rest {1e3 * min(p['forward_settle_s'], p['backward_settle_s']):.0f} ms "
        "after it fires",
        f"{'move':<22} {'rough':>8} {'+ pulse':>8} {'= bound':>8}   "
        f"{r['controller'] + ' settle':>14} {'ratio':>7}",
    ]
    for m in r["paper"]:
        lines.append(
            f"  {m['start_um']:7.1f} -> {m['target_um']:5.1f} um  {m['rough_s']:6.3f} s "
            f"{m['precision_s']:6.3f} s {m['bound_s']:6.3f} s   {s(m['settle_s']):>14} "
            f"{x(m['ratio']):>7}"
        )
    rnd = r["random"]
    lines += [
        f"{rnd['moves']} random moves (seed {rnd['seed']}): median bound "
        f"{s(rnd['median_bound_s'])}, median settle {s(rnd['median_settle_s'])}; "
        f"ratio median {x(rnd['median_ratio'])} "
        f"[<= 1.5x], p95 {x(rnd['p95_ratio'])}, best {x(rnd['best_ratio'])}"
        + (f"; {rnd['not_settled']} never settled" if rnd["not_settled"] else ""),
    ]
    return "\n".join(lines)
