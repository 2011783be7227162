"""The controller's nominal model of the stage: what a designer knows before the stage runs.

Numbers come from the reference parameters (paper Table 1 and spec/stage.md), never from the
plant being driven: a controller is judged on plants that differ from its model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from backend.hardware.sim_stage import Plant


@dataclass(frozen=True, slots=True)
class NominalModel:
    total_mass_kg: float
    damping_ns_per_m: float
    inductance_h: float
    resistance_ohm: float
    force_constant_n_per_a: float
    back_emf_vs_per_m: float
    coulomb_friction_n: float
    static_friction_n: float
    stribeck_velocity_m_per_s: float
    bristle_stiffness_n_per_m: float
    breakaway_ratio: float
    vcm_voltage_limit_v: float
    pzt_voltage_max_v: float
    sensor_resolution_m: float
    sensor_min_m: float
    sensor_max_m: float
    # The PZT's step per pulse, step = k (V - V0)^1.5 under the hold thrust, where commissioning
    # measured it (None: the controller's tuning has its own starting figures).
    pzt_step_gain_m: float | None = None
    pzt_threshold_v: float | None = None
    # The switching controller's parameters that commissioning chose for this stage, put over
    # its tuning: ("rough.pole_rad_s", 95.0), ("ifc.hold_thrust_fraction", 0.8), ... (none: the
    # tuning as it is).
    gains: tuple[tuple[str, float], ...] = ()

    @classmethod
    def from_params(cls, p: Plant) -> NominalModel:
        return cls(
            total_mass_kg=p.shaft_mass_kg + p.table_mass_kg,
            damping_ns_per_m=p.vcm_damping_ns_per_m,
            inductance_h=p.coil_inductance_h,
            resistance_ohm=p.coil_resistance_ohm,
            force_constant_n_per_a=p.force_constant_n_per_a,
            back_emf_vs_per_m=p.back_emf_constant_vs_per_m,
            coulomb_friction_n=p.coulomb_friction_n,
            static_friction_n=p.static_friction_n,
            stribeck_velocity_m_per_s=p.stribeck_velocity_m_per_s,
            bristle_stiffness_n_per_m=p.bristle_stiffness_n_per_m,
            breakaway_ratio=p.breakaway_ratio,
            vcm_voltage_limit_v=p.vcm_dac_range_v * p.vcm_amplifier_gain,
            pzt_voltage_max_v=p.pzt_dac_range_v * p.pzt_amplifier_gain,
            sensor_resolution_m=p.sensor_resolution_m,
            sensor_min_m=p.sensor_min_m,
            sensor_max_m=p.sensor_max_m,
        )

    @classmethod
    def reference(cls) -> NominalModel:
        return cls.from_params(Plant.reference())

    # Coefficients of the paper's eq. 9 with shaft and table moving together.
    @property
    def a2(self) -> float:
        return (
            self.force_constant_n_per_a * self.back_emf_vs_per_m
            + self.resistance_ohm * self.damping_ns_per_m
        ) / (self.total_mass_kg * self.inductance_h)

    @property
    def a3(self) -> float:
        return (
            self.total_mass_kg * self.resistance_ohm + self.damping_ns_per_m * self.inductance_h
        ) / (self.total_mass_kg * self.inductance_h)

    @property
    def b(self) -> float:
        return self.force_constant_n_per_a / (self.total_mass_kg * self.inductance_h)

    @property
    def coil_time_constant_s(self) -> float:
        return self.inductance_h / self.resistance_ohm

    def volts_for_force(self, force_n: float) -> float:
        """Steady VCM voltage for a thrust at standstill."""
        return force_n * self.resistance_ohm / self.force_constant_n_per_a

    def stribeck(self, speed_m_per_s: float) -> float:
        ratio = speed_m_per_s / self.stribeck_velocity_m_per_s
        return self.coulomb_friction_n + (
            self.static_friction_n - self.coulomb_friction_n
        ) * math.exp(-ratio * ratio)

    def reading_window_center(self, target_m: float) -> float:
        """Where to put the table so that the quantized reading stays within one count of the
        target: the target itself if it lies on the sensor's grid, else midway between the two
        counts around it (a rounding boundary, where the averaged reading is also sharpest)."""
        q = self.sensor_resolution_m
        counts = target_m / q
        nearest = round(counts)
        if abs(counts - nearest) < 1e-6:
            return nearest * q
        return (math.floor(counts) + 0.5) * q
