"""Commissioning's fits: the readings of each experiment of `backend.control.commissioning`
turned into measured values, each with its uncertainty and unit. A fit that does not hold (too
few samples, a negative resistance, a step that does not grow with amplitude) raises
`CommissioningError` naming it; `fit_problem` and `check_fits` judge an uncertainty against what
the controller needs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from backend.control.commissioning import (
    MAX_DRIVE_DELAY_TICKS,
    MOVING_M_S,
    SLIDING_M_S,
    WINDOW_TICKS,
    CommissioningError,
    Measured,
    Trace,
)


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
