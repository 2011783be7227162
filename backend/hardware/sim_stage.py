"""The simulated stage behind the stage interface, with fault injection for tests and demos.

This is the only module of the backend that imports the simulator.
"""

from __future__ import annotations

from backend.hardware.stage import Stage, StageFault, StageReading
from sim import SimStage, StageParams

INJECTABLE = {
    "sensor_dropout": StageFault.SENSOR_MISSING,
    "sensor_out_of_range": StageFault.SENSOR_OUT_OF_RANGE,
    "amplifier_overload": StageFault.AMPLIFIER_OVERLOAD,
    "pzt_open_circuit": StageFault.PZT_DRIVER,
}


class SimulatedStage(Stage):
    name = "simulator"

    def __init__(
        self, params: StageParams | None = None, seed: int = 0, initial_position_m: float = 0.0
    ) -> None:
        self.params = params or StageParams.reference()
        self._sim = SimStage(self.params, seed=seed, initial_position_m=initial_position_m)
        self._injected = StageFault.NONE
        # Load the compiled physics now, not in the first control tick.
        self._sim.advance(0.0)
        _ = self._sim.pzt_voltage_v

    @property
    def time_s(self) -> float:
        return self._sim.time_s

    @property
    def realtime(self) -> bool:
        return False

    def read(self) -> StageReading:
        r = self._sim.read()
        faults = self._injected
        if r.out_of_range:
            faults |= StageFault.SENSOR_OUT_OF_RANGE
        position = float("nan") if faults & StageFault.SENSOR_MISSING else r.position_m
        return StageReading(r.time_s, position, r.coil_current_a, faults)

    def set_vcm_voltage(self, volts: float) -> float:
        return self._sim.set_vcm_voltage(volts)

    def fire_pzt_pulse(self, amplitude_v: float, width_s: float) -> float:
        if self._injected & StageFault.PZT_DRIVER:
            return 0.0
        return self._sim.fire_pzt_pulse(amplitude_v, width_s)

    def advance(self, duration_s: float) -> None:
        self._sim.advance(duration_s)

    @property
    def pulse_active(self) -> bool:
        return self._sim.pulse_active

    @property
    def vcm_voltage_v(self) -> float:
        return self._sim.vcm_voltage_v

    @property
    def pzt_voltage_v(self) -> float:
        return self._sim.pzt_voltage_v

    def true_position_m(self) -> float | None:
        return self._sim.true_position_m

    def inject(self, fault: str) -> None:
        """Make the stage report a fault from now on (until clear_faults)."""
        if fault not in INJECTABLE:
            raise ValueError(f"fault must be one of {', '.join(INJECTABLE)}, got {fault!r}")
        self._injected |= INJECTABLE[fault]

    def clear_faults(self) -> None:
        self._injected = StageFault.NONE

    def scale_friction(self, factor: float) -> None:
        """Scale the table's dry friction in the running simulation (1.0: nominal): a stuck or
        contaminated guide, for the device emulator's fault injection."""
        self._sim.scale_friction(factor)
