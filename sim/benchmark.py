"""Drive patterns and the simulator benchmark: speed and accuracy against scipy references.

A drive pattern is a list of timed commands (VCM voltage steps and PZT pulses). The same pattern is
run on `SimStage` (1 ms ticks, as a controller drives it) and integrated by `scipy.integrate.
solve_ivp` on `sim.derivatives`, split at every input corner, so both see identical inputs.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from sim.electronics import dac_bipolar, dac_unipolar
from sim.params import StageParams
from sim.physics import STATE_SIZE, X_TABLE, derivatives
from sim.stage import SimStage

TICK_S = 1e-3
PULSE_WIDTH_S = 2e-3


@dataclass(frozen=True, slots=True)
class Command:
    """At tick `tick` (1 ms units): set the VCM voltage, or fire a PZT pulse of `volts`."""

    tick: int
    kind: str  # "vcm" or "pzt"
    volts: float


def thrust_voltage(params: StageParams, thrust_n: float) -> float:
    """Steady VCM voltage that gives a thrust of thrust_n at standstill."""
    return thrust_n / params.force_constant_n_per_a * params.coil_resistance_ohm


def stick_slip_move(start_tick: int, bursts: int, volts: float) -> list[Command]:
    """Open-loop VCM bursts (34 ms on, 60 ms off): each breaks the table away and lets it stick.

    At 4 V, five bursts carry the reference table about 440 um forward."""
    commands = []
    for b in range(bursts):
        t = start_tick + 94 * b
        commands += [Command(t, "vcm", volts), Command(t + 34, "vcm", 0.0)]
    return commands


def pulse_pattern(params: StageParams) -> tuple[list[Command], int]:
    """The 5 s benchmark pattern: a 450 um stick-slip move forward, 15 PZT pulses under a 2.2 N
    hold, the move back, 15 pulses under a -2.2 N hold. Returns (commands, duration in ticks)."""
    hold = thrust_voltage(params, 2.2)
    amplitudes = np.linspace(20.0, 100.0, 15)
    cmds = stick_slip_move(0, 5, 4.0)
    cmds.append(Command(500, "vcm", hold))
    cmds += [Command(600 + 100 * i, "pzt", float(a)) for i, a in enumerate(amplitudes)]
    cmds += stick_slip_move(2500, 4, -4.0)
    cmds.append(Command(2900, "vcm", -hold))
    cmds += [Command(3000 + 100 * i, "pzt", float(a)) for i, a in enumerate(amplitudes)]
    return sorted(cmds, key=lambda c: c.tick), 5000


def run_stage(
    params: StageParams, commands: list[Command], ticks: int, stage: SimStage | None = None
) -> tuple[NDArray[np.float64], float]:
    """Run the pattern on SimStage in 1 ms ticks; returns (true state at the end, wall seconds)."""
    stage = stage or SimStage(params, seed=0)
    by_tick: dict[int, list[Command]] = {}
    for c in commands:
        by_tick.setdefault(c.tick, []).append(c)
    start = time.perf_counter()
    for tick in range(ticks):
        for c in by_tick.get(tick, ()):
            if c.kind == "vcm":
                stage.set_vcm_voltage(c.volts)
            else:
                stage.fire_pzt_pulse(c.volts, PULSE_WIDTH_S)
        stage.advance(TICK_S)
        stage.read()
    return stage.true_state, time.perf_counter() - start


def _segments(
    params: StageParams, commands: list[Command], ticks: int
) -> list[tuple[float, float, float, float, float]]:
    """(t_start, t_end, v_vcm, v_pzt_start, v_pzt_end): inputs linear within each segment."""
    edge = params.pzt_edge_s
    gain_v, gain_p = params.vcm_amplifier_gain, params.pzt_amplifier_gain
    corners = {0.0, ticks * TICK_S}
    vcm_changes: list[tuple[float, float]] = [(0.0, 0.0)]
    pulses: list[tuple[float, float]] = []
    for c in commands:
        t = c.tick * TICK_S
        if c.kind == "vcm":
            v = dac_bipolar(c.volts / gain_v, params.vcm_dac_range_v, params.dac_bits) * gain_v
            vcm_changes.append((t, v))
            corners.add(t)
        else:
            v = dac_unipolar(c.volts / gain_p, params.pzt_dac_range_v, params.dac_bits) * gain_p
            pulses.append((t, v))
            corners.update((t, t + edge, t + PULSE_WIDTH_S, t + PULSE_WIDTH_S + edge))

    def vcm_at(t: float) -> float:
        return [v for (tc, v) in vcm_changes if tc <= t][-1]

    def pzt_at(t: float) -> float:
        for t0, a in pulses:
            knots = (t0, t0 + edge, t0 + PULSE_WIDTH_S, t0 + PULSE_WIDTH_S + edge)
            if knots[0] <= t <= knots[3]:
                return float(np.interp(t, knots, (0.0, a, a, 0.0)))
        return 0.0

    times = sorted(corners)
    return [(a, b, vcm_at(a), pzt_at(a), pzt_at(b)) for a, b in itertools.pairwise(times)]


def run_reference(
    params: StageParams, commands: list[Command], ticks: int, method: str, rtol: float, atol: float
) -> tuple[NDArray[np.float64], float, int]:
    """solve_ivp on sim.derivatives, split at every input corner: (state, wall seconds, evals)."""
    x = np.zeros(STATE_SIZE)
    evals = 0
    start = time.perf_counter()
    for t_a, t_b, v_vcm, p_a, p_b in _segments(params, commands, ticks):
        slope = (p_b - p_a) / (t_b - t_a)

        def f(
            t: float,
            y: NDArray[np.float64],
            t_a: float = t_a,
            p_a: float = p_a,
            slope: float = slope,
            v_vcm: float = v_vcm,
        ) -> NDArray[np.float64]:
            return derivatives(y, v_vcm, p_a + slope * (t - t_a), params)

        sol = solve_ivp(f, (t_a, t_b), x, method=method, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"{method} failed at t = {t_a:.6f} s: {sol.message}")
        evals += sol.nfev
        x = sol.y[:, -1]
    return x, time.perf_counter() - start, evals


def pulse_case(amplitude_v: float) -> tuple[list[Command], int]:
    """A single 2 ms pulse under a 2.2 N forward thrust, 50 ms after the thrust is applied."""
    hold = thrust_voltage(StageParams.reference(), 2.2)
    return [Command(0, "vcm", hold), Command(50, "pzt", amplitude_v)], 100


def run_benchmark(radau: bool = True, lsoda_rtol: float = 1e-8) -> dict[str, Any]:
    """All figures of the simulator benchmark, as one JSON-ready dict.

    Accuracy: table position against solve_ivp Radau (rtol 1e-10) on single pulses and on the
    stick-slip move, for SimStage and for LSODA at `lsoda_rtol`. Speed: the 5 s pattern on
    SimStage (median of 5) and on LSODA at that same tolerance, split at every input corner.
    """
    params = StageParams.reference()
    run_stage(params, *pulse_case(10.0))  # compile or load the cache outside the timings
    lsoda_atol = lsoda_rtol * 1e-5

    accuracy = []
    cases = [(f"pulse {a:g} V under 2.2 N", *pulse_case(a)) for a in (10.0, 30.0, 100.0)]
    cases.append(("450 um open-loop stick-slip move", stick_slip_move(0, 5, 4.0), 500))
    if radau:
        for name, cmds, ticks in cases:
            ours, _ = run_stage(params, cmds, ticks)
            ref, ref_wall, _ = run_reference(params, cmds, ticks, "Radau", 1e-10, 1e-14)
            lsoda, _, _ = run_reference(params, cmds, ticks, "LSODA", lsoda_rtol, lsoda_atol)
            accuracy.append(
                {
                    "case": name,
                    "table_position_um": ref[X_TABLE] * 1e6,
                    "error_nm": abs(ours[X_TABLE] - ref[X_TABLE]) * 1e9,
                    "lsoda_error_nm": abs(lsoda[X_TABLE] - ref[X_TABLE]) * 1e9,
                    "radau_wall_s": ref_wall,
                }
            )

    cmds, ticks = pulse_pattern(params)
    walls = []
    for _ in range(5):
        stage = SimStage(params, seed=0)
        final, wall = run_stage(params, cmds, ticks, stage)
        walls.append(wall)
    sim_s = ticks * TICK_S
    wall = float(np.median(walls))
    result: dict[str, Any] = {
        "pattern": "5 s: 450 um stick-slip move, 15 pulses at +2.2 N, move back, 15 at -2.2 N",
        "sim_time_s": sim_s,
        "wall_time_s": wall,
        "real_time_factor": sim_s / wall,
        "integrator": stage.integrator_stats,
        "final_position_um": final[X_TABLE] * 1e6,
        "accuracy_vs_radau": accuracy,
        "worst_error_nm": max((a["error_nm"] for a in accuracy), default=None),
        "lsoda_worst_error_nm": max((a["lsoda_error_nm"] for a in accuracy), default=None),
    }
    if radau:
        lsoda, lsoda_wall, nfev = run_reference(
            params, cmds, ticks, "LSODA", lsoda_rtol, lsoda_atol
        )
        result["lsoda"] = {
            "rtol": lsoda_rtol,
            "atol": lsoda_atol,
            "wall_time_s": lsoda_wall,
            "evaluations": nfev,
            "pattern_difference_nm": abs(lsoda[X_TABLE] - final[X_TABLE]) * 1e9,
        }
        result["speedup_over_lsoda"] = lsoda_wall / wall
    return result
