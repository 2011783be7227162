"""Run moves on the simulated stage in simulated time, as fast as the machine allows.

Each 1 ms tick: read the stage (quantized sensor, measured current), let the controller compute,
apply its commands, record one telemetry sample, advance the physics by 1 ms.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from backend.control.model import NominalModel
from backend.control.pid import PidController
from backend.control.switching import SwitchingController
from backend.control.tunings import CONTROLLER_NAMES, SWITCHING_TUNINGS
from backend.scenario.metrics import MoveMetrics, move_metrics
from sim import SimStage, StageParams

TICK_S = 1e-3
MODES = ("idle", "rough", "precision", "holding")
TELEMETRY_COLUMNS = (
    "t_s",
    "target_um",
    "position_um",
    "true_position_um",
    "vcm_voltage_v",
    "pzt_voltage_v",
    "coil_current_a",
    "mode",
    "u_eq_v",
    "delta_u_v",
)


class Controller(Protocol):
    mode: str
    target_m: float
    vcm_voltage_v: float
    pulse_amplitude_v: float
    pulse_width_s: float

    @property
    def pulses(self) -> int: ...
    @property
    def u_eq_v(self) -> float: ...
    @property
    def delta_u_v(self) -> float: ...
    def reset(self, position_m: float) -> None: ...
    def set_target(self, target_m: float, position_m: float, current_a: float) -> None: ...
    def tick(self, position_m: float, current_a: float) -> None: ...


def make_controller(name: str, model: NominalModel | None = None) -> Controller:
    """A fresh controller by tuning name: hybrid, paper or pid."""
    if name == "pid":
        return PidController(model)
    if name in SWITCHING_TUNINGS:
        return SwitchingController(SWITCHING_TUNINGS[name], model)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}")


@dataclass
class Telemetry:
    """1 kHz samples of a run, one array per column."""

    columns: dict[str, NDArray[Any]] = field(default_factory=dict)

    @classmethod
    def allocate(cls, n: int) -> Telemetry:
        cols: dict[str, NDArray[Any]] = {c: np.zeros(n) for c in TELEMETRY_COLUMNS if c != "mode"}
        cols["mode"] = np.zeros(n, dtype=np.int8)
        return cls(cols)


@dataclass
class RunResult:
    controller: str
    sim_time_s: float
    wall_time_s: float
    moves: list[MoveMetrics]
    telemetry: Telemetry

    def as_dict(self, scenario: str) -> dict[str, Any]:
        return {
            "scenario": scenario,
            "controller": self.controller,
            "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
            "moves": [m.as_dict() for m in self.moves],
        }


def run_moves(
    controller_name: str,
    targets_m: Sequence[float],
    window_s: float | Sequence[float],
    params: StageParams | None = None,
    seed: int = 0,
    start_m: float = 0.0,
    tol_m: float = 10e-9,
    progress: Callable[[int, int], None] | None = None,
) -> RunResult:
    """Consecutive moves from rest at start_m; each target holds for its window."""
    params = params or StageParams.reference()
    windows = [window_s] * len(targets_m) if isinstance(window_s, (int, float)) else list(window_s)
    ticks_per = [round(w / TICK_S) for w in windows]
    stage = SimStage(params, seed=seed, initial_position_m=start_m)
    ctrl = make_controller(controller_name)
    ctrl.reset(stage.read().position_m)
    tel = Telemetry.allocate(sum(ticks_per))
    c = tel.columns
    mode_index = {m: i for i, m in enumerate(MODES)}
    moves: list[MoveMetrics] = []
    k = 0
    wall0 = time.perf_counter()
    for j, (target, n) in enumerate(zip(targets_m, ticks_per, strict=True)):
        first = k
        start_pos = stage.true_position_m
        pulses0 = stage.pulses_fired
        reading = stage.read()
        ctrl.set_target(target, reading.position_m, reading.coil_current_a)
        for _ in range(n):
            if _ > 0:
                reading = stage.read()
            ctrl.tick(reading.position_m, reading.coil_current_a)
            stage.set_vcm_voltage(ctrl.vcm_voltage_v)
            if ctrl.pulse_amplitude_v > 0.0 and not stage.pulse_active:
                stage.fire_pzt_pulse(ctrl.pulse_amplitude_v, ctrl.pulse_width_s)
            c["t_s"][k] = reading.time_s
            c["target_um"][k] = target * 1e6
            c["position_um"][k] = reading.position_m * 1e6
            c["true_position_um"][k] = stage.true_position_m * 1e6
            c["vcm_voltage_v"][k] = stage.vcm_voltage_v
            c["pzt_voltage_v"][k] = stage.pzt_voltage_v
            c["coil_current_a"][k] = reading.coil_current_a
            c["mode"][k] = mode_index.get(ctrl.mode, 0)
            c["u_eq_v"][k] = ctrl.u_eq_v
            c["delta_u_v"][k] = ctrl.delta_u_v
            stage.advance(TICK_S)
            k += 1
        sl = slice(first, k)
        moves.append(
            move_metrics(
                c["t_s"][sl],
                target,
                start_pos,
                c["position_um"][sl] * 1e-6,
                c["true_position_um"][sl] * 1e-6,
                stage.pulses_fired - pulses0,
                tol_m,
            )
        )
        if progress:
            progress(j + 1, len(targets_m))
    wall = time.perf_counter() - wall0
    return RunResult(controller_name, k * TICK_S, wall, moves, tel)


def warm_up(params: StageParams | None = None) -> None:
    """Load (or compile) the integrator before anything is timed."""
    stage = SimStage(params or StageParams.reference())
    stage.fire_pzt_pulse(10.0, 1e-3)
    stage.advance(2e-3)


def paper_targets() -> tuple[list[float], list[float]]:
    """The paper scenario: 450 um at t = 0, 200 um at t = 2.5 s, end at 5 s."""
    return [450e-6, 200e-6], [2.5, 2.5]


def random_targets(count: int, seed: int) -> list[float]:
    rng = np.random.default_rng(seed)
    return [float(v) for v in rng.uniform(20e-6, 480e-6, size=count)]
