"""Drive the control laws on the simulated stage tick by tick, the way
backend/scenario/runner.py does, with room for a test to act between ticks (push the table behind
the controller's back, command a new target) and a record of what happened."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from backend.control.estimator import RigidObserver
from backend.control.ifc import IfcTuning, ImpactForceController
from backend.control.model import NominalModel
from backend.control.switching import SwitchingController, SwitchingTuning
from sim import SimStage, StageParams

TICK_S = 1e-3


@dataclass
class Record:
    mode: list[str] = field(default_factory=list)
    reading_m: list[float] = field(default_factory=list)
    true_m: list[float] = field(default_factory=list)
    true_speed_m_s: list[float] = field(default_factory=list)
    velocity_estimate_m_s: list[float] = field(default_factory=list)
    pulse_v: list[float] = field(default_factory=list)

    def array(self, name: str) -> np.ndarray:
        return np.array(getattr(self, name))

    def transitions(self, start: int = 0) -> list[tuple[int, str]]:
        """(tick, mode) at each change of mode from tick `start` on."""
        out: list[tuple[int, str]] = []
        for k in range(start, len(self.mode)):
            if not out or self.mode[k] != out[-1][1]:
                out.append((k, self.mode[k]))
        return out


class Loop:
    """A SwitchingController closing the loop on a SimStage, 1 ms per tick."""

    def __init__(
        self,
        tuning: SwitchingTuning,
        params: StageParams | None = None,
        seed: int = 0,
        start_m: float = 0.0,
    ) -> None:
        self.stage = SimStage(
            params or StageParams.reference(), seed=seed, initial_position_m=start_m
        )
        self.ctrl = SwitchingController(tuning)
        self.ctrl.reset(self.stage.read().position_m)
        self.record = Record()

    @property
    def ticks(self) -> int:
        return len(self.record.mode)

    def command(self, target_m: float) -> None:
        reading = self.stage.read()
        self.ctrl.set_target(target_m, reading.position_m, reading.coil_current_a)

    def run(self, seconds: float, push_v: float | None = None) -> None:
        """Tick for `seconds`; with push_v the VCM is driven at push_v instead of the
        controller's command (a disturbance the controller does not know about)."""
        rec, stage, ctrl = self.record, self.stage, self.ctrl
        for _ in range(round(seconds / TICK_S)):
            reading = stage.read()
            ctrl.tick(reading.position_m, reading.coil_current_a)
            stage.set_vcm_voltage(ctrl.vcm_voltage_v if push_v is None else push_v)
            if ctrl.pulse_amplitude_v > 0.0 and not stage.pulse_active:
                stage.fire_pzt_pulse(ctrl.pulse_amplitude_v, ctrl.pulse_width_s)
            rec.mode.append(ctrl.mode)
            rec.reading_m.append(reading.position_m)
            rec.true_m.append(stage.true_position_m)
            rec.true_speed_m_s.append(float(stage.true_state[3]))
            rec.velocity_estimate_m_s.append(ctrl.velocity_m_per_s)
            rec.pulse_v.append(ctrl.pulse_amplitude_v)
            stage.advance(TICK_S)

    def settle_into_holding(self, target_m: float, limit_s: float = 1.0) -> None:
        """Command target_m and run until the controller holds it (at most limit_s), then 50 ms."""
        self.command(target_m)
        for _ in range(round(limit_s / 0.01)):
            self.run(0.01)
            if self.ctrl.mode == "holding":
                self.run(0.05)
                return
        raise AssertionError(f"not holding {target_m * 1e6:.3f} um after {limit_s} s")


@dataclass
class Pulse:
    tick: int
    amplitude_v: float
    direction: float
    gain_m: float  # the step model's gain used to size this pulse
    before_m: float  # true table position when fired
    after_m: float = float("nan")  # true table position one PZT period later


@dataclass
class IfcRun:
    pulses: list[Pulse]
    locked_tick: int | None
    true_error_m: float
    reading_error_m: float


def run_ifc(
    tuning: SwitchingTuning,
    ifc_tuning: IfcTuning,
    start_m: float,
    target_m: float,
    seconds: float = 1.5,
    params: StageParams | None = None,
    seed: int = 0,
) -> IfcRun:
    """The IFC alone, from rest at start_m (coil off), toward a target a few um away.
    Standstill comes from the kinematic observer as in SwitchingController."""
    model = NominalModel.reference()
    stage = SimStage(params or StageParams.reference(), seed=seed, initial_position_m=start_m)
    obs = RigidObserver.kinematic(TICK_S, tuning.observer_bandwidth_rad_s)
    reading = stage.read()
    obs.reset(reading.position_m)
    ifc = ImpactForceController(model, ifc_tuning, TICK_S)
    ifc.start(target_m, reading.position_m, reading.coil_current_a)
    still = 0
    pulses: list[Pulse] = []
    locked: int | None = None
    for k in range(round(seconds / TICK_S)):
        reading = stage.read()
        obs.update(reading.position_m, reading.coil_current_a)
        still = still + 1 if abs(obs.velocity) < tuning.standstill_m_per_s else 0
        ifc.update(target_m, reading.position_m, still >= tuning.standstill_ticks)
        stage.set_vcm_voltage(ifc.vcm_voltage_v)
        if ifc.pulse_amplitude_v > 0.0 and not stage.pulse_active:
            gain = ifc._k[0 if ifc.direction > 0 else 1]  # private: the law's step model
            pulses.append(
                Pulse(k, ifc.pulse_amplitude_v, ifc.direction, gain, stage.true_position_m)
            )
            stage.fire_pzt_pulse(ifc.pulse_amplitude_v, ifc_tuning.pulse_width_s)
        if pulses and k == pulses[-1].tick + ifc_tuning.pzt_period_ticks - 1:
            pulses[-1].after_m = stage.true_position_m
        if ifc.locked and locked is None:
            locked = k
        stage.advance(TICK_S)
    return IfcRun(
        pulses, locked, target_m - stage.true_position_m, target_m - stage.read().position_m
    )
