"""Tuning from a stage's identified model: the switching controller's parameters (IVSC gains and
boundary layer, the reference's speed and acceleration, the breakaway forcing, the switching
threshold, the holding thrust) chosen by optimising settle time over a seeded batch of simulated
moves on a plant built from what commissioning measured, the candidates of each round run in
parallel on the machine's cores.

The search is a coordinate descent: each parameter in turn scaled up and down; a candidate is
kept only if it settles at least as many moves and lowers the median settle time by more than
MIN_GAIN (so noise of the batch is not taken for an improvement). Its result is a proposal:
the stage itself then decides (validation moves in `backend.runtime.commission`).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from backend.control.model import NominalModel
from backend.control.tunings import SWITCHING_TUNINGS
from backend.hardware.sim_stage import Plant, SimulatedStage
from backend.runtime import commands as cmd
from backend.runtime.lockstep import LockstepBench

# Scaled in this order, by these factors, in two rounds (coarse, then fine).
PARAMETERS = (
    "rough.max_accel_m_s2",
    "rough.max_speed_m_s",
    "rough.pole_rad_s",
    "rough.switching_gain_v",
    "rough.boundary_layer",
    "rough.breakaway_margin",
    "switch_error_m",
    "ifc.hold_thrust_fraction",
)
ROUNDS = ((0.7, 1.4), (0.85, 1.18))
BOUNDS = {  # what a stage may be given, whatever the batch says
    "rough.breakaway_margin": (1.0, 1.5),
    "ifc.hold_thrust_fraction": (0.5, 0.84),
    "switch_error_m": (1e-6, 10e-6),
}
UNITS = {
    "rough.max_accel_m_s2": "m/s^2",
    "rough.max_speed_m_s": "m/s",
    "rough.pole_rad_s": "rad/s",
    "rough.switching_gain_v": "V",
    "rough.boundary_layer": "",
    "rough.breakaway_margin": "(of the static friction)",
    "switch_error_m": "m",
    "ifc.hold_thrust_fraction": "(of the kinetic friction)",
}
MIN_GAIN = 0.02  # a candidate must lower the batch's median by more than 2 %
MOVES = 24
WINDOW_S = 1.0


def plant_from_model(model: NominalModel, noise_m: float | None = None) -> Plant:
    """A simulated plant with the identified mass, coil, motor and friction (the rest, the PZT's
    mechanics among it, the reference's: the precision law learns the step gain online)."""
    ref = Plant.reference()
    changes: dict[str, Any] = {
        "table_mass_kg": max(model.total_mass_kg - ref.shaft_mass_kg, 0.05),
        "coil_resistance_ohm": model.resistance_ohm,
        "coil_inductance_h": model.inductance_h,
        "force_constant_n_per_a": model.force_constant_n_per_a,
        "back_emf_constant_vs_per_m": model.back_emf_vs_per_m,
        "coulomb_friction_n": model.coulomb_friction_n,
        "static_friction_n": max(model.static_friction_n, model.coulomb_friction_n * 1.0001),
        "bristle_stiffness_n_per_m": model.bristle_stiffness_n_per_m,
    }
    if noise_m is not None and noise_m > 0.0:
        changes["sensor_noise_m"] = noise_m
    return ref.replace(**changes)


def score(
    model: NominalModel, plant: Plant, seed: int, count: int = MOVES, controller: str = "hybrid"
) -> tuple[int, float]:
    """(moves settled within WINDOW_S, median time to settled) over `count` seeded random moves
    from the middle of the range, in lockstep, with this controller."""
    stage = SimulatedStage(plant, seed=seed, initial_position_m=240e-6)
    config = cmd.ServoConfig.for_sensor(
        plant.sensor_min_m, plant.sensor_max_m, controller=controller
    )
    rng = np.random.default_rng(seed)
    lo, hi = config.soft_min_m + 40e-6, config.soft_max_m - 40e-6
    targets = [float(t) for t in rng.uniform(lo, hi, count)]
    times = LockstepBench(stage, config, model).moves(model, targets, WINDOW_S)
    return sum(t <= WINDOW_S for t in times), float(np.median(times))


def _score_gains(
    args: tuple[NominalModel, Plant, int, tuple[tuple[str, float], ...], str],
) -> Any:
    model, plant, seed, gains, controller = args
    return score(dataclasses.replace(model, gains=gains), plant, seed, controller=controller)


def _base_value(controller: str, name: str) -> float:
    """The parameter as the controller's tuning has it."""
    tuning = SWITCHING_TUNINGS[controller]
    part, _, field_name = name.rpartition(".")
    holder = {"rough": tuning.rough, "ifc": tuning.ifc, "": tuning}[part]
    return float(getattr(holder, field_name))


def tune(
    model: NominalModel,
    plant: Plant,
    seed: int = 11,
    workers: int | None = None,
    progress: Any = None,
    controller: str = "hybrid",
) -> dict[str, Any]:
    """The gains of `controller` (a switching one) for `model` (its own gains, if any, as the
    start) and how the batch scored them."""
    say = progress or (lambda _text: None)
    workers = workers or max(1, min(os.cpu_count() or 1, 4))
    gains = dict(model.gains)
    start = _score_gains((model, plant, seed, tuple(sorted(gains.items())), controller))
    best = start
    evaluated = 1
    context = multiprocessing.get_context("spawn")  # never fork a threaded server
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        for factors in ROUNDS:
            for name in PARAMETERS:
                base = gains.get(name, _base_value(controller, name))
                lo, hi = BOUNDS.get(name, (0.0, float("inf")))
                values = [min(max(base * f, lo), hi) for f in factors]
                values = [v for v in values if v != base]
                if not values:
                    continue
                trials = [tuple(sorted({**gains, name: v}.items())) for v in values]
                jobs = [(model, plant, seed, t, controller) for t in trials]
                results = list(pool.map(_score_gains, jobs))
                evaluated += len(results)
                for value, result in zip(values, results, strict=True):
                    settled, median = result
                    if settled >= best[0] and median < best[1] * (1.0 - MIN_GAIN):
                        best, gains[name] = result, value
                say(f"{name} = {gains.get(name, base):.4g}: median {best[1]:.3f} s")
    return {
        "gains": gains,
        "moves": MOVES,
        "before": {"settled": start[0], "median_s": start[1]},
        "after": {"settled": best[0], "median_s": best[1]},
        "evaluated": evaluated,
    }
