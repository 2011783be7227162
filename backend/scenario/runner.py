"""Run moves on the simulated stage in simulated time, as fast as the machine allows.

The axis's own servo runs here in lockstep: each 1 ms tick the stage is read (quantized sensor,
measured current), the servo supervises, the controller computes, the commands go to the stage,
one telemetry sample is written and the physics advances 1 ms. It is the code the console runs
live on a clock, so what `bench control` measures is what a user gets.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from backend.control.model import NominalModel
from backend.hardware.sim_stage import SimulatedStage, load_plant
from backend.hardware.stage import TICK_S
from backend.runtime import commands as cmd
from backend.runtime.metrics import MoveMetrics, move_metrics
from backend.runtime.servo import Servo
from backend.runtime.telemetry import TelemetryRing


@dataclass
class Telemetry:
    """1 kHz samples of a run, one array per column (backend.records.TELEMETRY)."""

    columns: dict[str, NDArray[Any]] = field(default_factory=dict)


@dataclass
class RunResult:
    controller: str
    sim_time_s: float
    wall_time_s: float
    moves: list[MoveMetrics]
    telemetry: Telemetry
    events: list[cmd.Event] = field(default_factory=list)
    # Per tick, ns of the machine's time: the servo's tick (safety, controller, move, plan,
    # telemetry sample) and the simulated stage's step (the physics 1 ms on, the next reading).
    servo_ns: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    stage_ns: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))

    def as_dict(self, scenario: str) -> dict[str, Any]:
        return {
            "scenario": scenario,
            "controller": self.controller,
            "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
            "moves": [m.as_dict() for m in self.moves],
        }


def servo_config(params: Any, controller: str, tol_m: float) -> cmd.ServoConfig:
    """The console's default configuration of an axis on this plant."""
    return cmd.ServoConfig.for_sensor(
        params.sensor_min_m, params.sensor_max_m, tolerance_m=tol_m, controller=controller
    )


def run_moves(
    controller_name: str,
    targets_m: Sequence[float],
    window_s: float | Sequence[float],
    params: Any = None,
    seed: int = 0,
    start_m: float = 0.0,
    tol_m: float = 10e-9,
    progress: Callable[[int, int], None] | None = None,
    model: NominalModel | None = None,
) -> RunResult:
    """Consecutive moves from rest at start_m; each target holds for its window. `model`: what
    the controller is built on (a commissioned stage's; default the reference)."""
    params = params or load_plant(None)
    windows = [window_s] * len(targets_m) if isinstance(window_s, (int, float)) else list(window_s)
    ticks_per = [round(w / TICK_S) for w in windows]
    total = sum(ticks_per)
    stage = SimulatedStage(params, seed=seed, initial_position_m=start_m)
    ring = TelemetryRing(capacity=total + 1)
    events: list[cmd.Event] = []
    # No operator watches a scenario: a move may take its whole window, however long.
    config = replace(servo_config(params, controller_name, tol_m), move_timeout_s=math.inf)
    servo = Servo(stage, config, model or NominalModel.reference(), ring, events.append)
    readings = stage.readings
    stage.collect()
    servo.observe(readings[0])
    moves: list[MoveMetrics] = []
    servo_ns = np.zeros(total, np.int64)
    stage_ns = np.zeros(total, np.int64)
    clock = time.perf_counter_ns
    k = 0
    wall0 = time.perf_counter()
    for j, (target, n) in enumerate(zip(targets_m, ticks_per, strict=True)):
        first = k
        start_pos = stage.true_position_m
        pulses0 = stage.pulses_fired
        if servo.mode.latched:  # as an operator would: reset, then the next move
            servo.command(cmd.Reset(j))
        servo.command(cmd.Move(f"move-{j}", target))
        for i in range(k, k + n):
            t0 = clock()
            servo.tick(readings[0])
            t1 = clock()
            stage.advance()
            stage.collect()
            servo_ns[i] = t1 - t0
            stage_ns[i] = clock() - t1
        k += n
        _, c = ring.read(first, n)
        moves.append(
            move_metrics(
                c["t_s"],
                target,
                start_pos,
                c["position_um"] * 1e-6,
                c["true_position_um"] * 1e-6,
                stage.pulses_fired - pulses0,
                tol_m,
            )
        )
        if progress:
            progress(j + 1, len(targets_m))
    wall = time.perf_counter() - wall0
    _, columns = ring.read(0, total)
    columns.pop("seq")
    return RunResult(
        controller_name, k * TICK_S, wall, moves, Telemetry(columns), events, servo_ns, stage_ns
    )


def warm_up(params: Any = None) -> None:
    """Load (or compile) the integrator before anything is timed."""
    run_moves("hybrid", [1e-6], 0.01, params=params)


def paper_targets() -> tuple[list[float], list[float]]:
    """The paper scenario: 450 um at t = 0, 200 um at t = 2.5 s, end at 5 s."""
    return [450e-6, 200e-6], [2.5, 2.5]


def random_targets(count: int, seed: int) -> list[float]:
    rng = np.random.default_rng(seed)
    return [float(v) for v in rng.uniform(20e-6, 480e-6, size=count)]
