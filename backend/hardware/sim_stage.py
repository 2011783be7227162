"""The simulated stage behind the stage interface, with fault injection for tests and demos.

With the device emulator, the only module of the backend that imports the simulator: everything
else reaches the plant through the Stage interface, a plant file through `load_plant`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from backend.hardware.stage import TICK_S, DrivePlan, Stage, StageFault
from sim.errors import SimulatorStalled
from sim.params import ParameterError, StageParams

if TYPE_CHECKING:
    from sim.stage import SimStage
    from sim.vcm_alone import VcmAlone

INJECTABLE = {
    "sensor_dropout": StageFault.SENSOR_MISSING,
    "sensor_out_of_range": StageFault.SENSOR_OUT_OF_RANGE,
    "amplifier_overload": StageFault.AMPLIFIER_OVERLOAD,
    "pzt_open_circuit": StageFault.PZT_DRIVER,
}


_OUT_OF_RANGE = int(StageFault.SENSOR_OUT_OF_RANGE)
_MISSING = int(StageFault.SENSOR_MISSING)
_SIMULATOR = int(StageFault.SIMULATOR)
_PZT_DRIVER = int(StageFault.PZT_DRIVER)


Plant = StageParams  # a simulated plant's parameters, as code outside the adapter names them


def plant_from_values(values: dict[str, Any] | None) -> StageParams:
    """A plant from its TOML values (None: the reference plant)."""
    return StageParams.from_mapping(values) if values else StageParams.reference()


def vcm_alone(params: StageParams, seed: int, dt_s: float) -> VcmAlone:
    """The VCM alone on the simulated bench (the paper's identification experiment)."""
    from sim.vcm_alone import VcmAlone

    return VcmAlone(params, seed, dt_s=dt_s)


def benchmark_simulator(**options: Any) -> dict[str, Any]:
    """The simulator's own benchmark (speed, accuracy against a reference solver)."""
    from sim.benchmark import run_benchmark

    result: dict[str, Any] = run_benchmark(**options)
    return result


class PlantError(ValueError):
    """A plant parameter file that cannot be used; the message names the key and the rule."""


def load_plant(path: str | None) -> StageParams:
    """The reference plant, or the one a TOML file describes."""
    if path is None:
        return StageParams.reference()
    try:
        return StageParams.from_toml(path)
    except ParameterError as exc:
        raise PlantError(str(exc)) from None


def plant_values(params: StageParams | None = None) -> dict[str, Any]:
    """A plant's parameters as plain values, keyed as in the TOML file (the reference plant by
    default), with the derived sensor and drive figures a controller's model needs."""
    p = params or StageParams.reference()
    values = p.as_dict()
    values["vcm_voltage_limit_v"] = p.vcm_dac_range_v * p.vcm_amplifier_gain
    values["pzt_voltage_max_v"] = p.pzt_dac_range_v * p.pzt_amplifier_gain
    return values


class SimulatedStage(Stage):
    name = "simulator"

    def __init__(
        self,
        params: StageParams | None = None,
        seed: int = 0,
        initial_position_m: float = 0.0,
        start_time_s: float = 0.0,
    ) -> None:
        super().__init__(batch=1)
        self.params = params or StageParams.reference()
        self._seed = seed
        self._sim = self._new_sim(initial_position_m, start_time_s)
        self._injected = 0  # StageFault bits
        self._fresh = True  # the reading at the start is waiting to be collected
        self._stalled: str | None = None
        self.stall_replay: dict[str, Any] | None = None  # taken by whoever writes it out
        # Load the compiled physics now, not in the first control tick.
        self._sim.advance(0.0)
        _ = self._sim.pzt_voltage_v

    def _new_sim(self, position_m: float, time_s: float) -> SimStage:
        from sim.stage import SimStage  # the compiled physics, loaded by the first stage

        return SimStage(
            self.params, seed=self._seed, initial_position_m=position_m, start_time_s=time_s
        )

    @property
    def time_s(self) -> float:
        return self._sim.time_s

    @property
    def realtime(self) -> bool:
        return False

    def collect(self) -> int:
        if not self._fresh:
            return 0
        self._fresh = False
        sim = self._sim
        r = sim.read()
        faults = self._injected
        if r.out_of_range:
            faults |= _OUT_OF_RANGE
        if self._stalled is not None:
            faults |= _SIMULATOR
        reading = self.readings[0]
        reading.time_s = r.time_s
        reading.position_m = math.nan if faults & _MISSING else r.position_m
        reading.coil_current_a = r.coil_current_a
        reading.vcm_voltage_v = sim.vcm_voltage_v
        reading.pzt_voltage_v = sim.pzt_voltage_v
        reading.faults = faults
        reading.true_position_m = sim.true_position_m
        return 1

    def send(self, plan: DrivePlan) -> None:
        sim = self._sim
        sim.set_vcm_voltage(float(plan.vcm_v[0]))
        if (
            plan.pulse_amplitude_v > 0.0
            and not sim.pulse_active
            and not self._injected & _PZT_DRIVER
        ):
            sim.fire_pzt_pulse(plan.pulse_amplitude_v, plan.pulse_width_s)

    def advance(self) -> None:
        self._fresh = True
        if self._stalled is not None:
            return
        try:
            self._sim.advance(TICK_S)
        except SimulatorStalled as exc:
            self._stalled = str(exc)
            self.stall_replay = exc.replay
            self._sim.set_vcm_voltage(0.0)

    def zero_drives(self) -> None:
        self._sim.set_vcm_voltage(0.0)
        self._sim.cut_pzt_pulse()

    def fault_detail(self) -> str | None:
        return self._stalled

    def reset_faults(self) -> None:
        """After a stalled integrator the simulation starts again at rest where the table was."""
        if self._stalled is not None:
            self._sim = self._new_sim(self._sim.true_position_m, self._sim.time_s)
            self._stalled = None

    @property
    def vcm_voltage_v(self) -> float:
        return self._sim.vcm_voltage_v

    @property
    def pzt_voltage_v(self) -> float:
        return self._sim.pzt_voltage_v

    @property
    def true_position_m(self) -> float:
        return self._sim.true_position_m

    @property
    def pulses_fired(self) -> int:
        return self._sim.pulses_fired

    @property
    def can_inject(self) -> bool:
        return True

    def inject(self, fault: str) -> None:
        """Make the stage report a fault from now on (until clear_faults)."""
        if fault not in INJECTABLE:
            raise ValueError(f"fault must be one of {', '.join(INJECTABLE)}, got {fault!r}")
        self._injected |= int(INJECTABLE[fault])

    def clear_faults(self) -> None:
        self._injected = 0

    def scale_friction(self, factor: float) -> None:
        """Scale the table's dry friction in the running simulation (1.0: nominal): a stuck or
        contaminated guide, for the device emulator's fault injection."""
        self._sim.scale_friction(factor)
