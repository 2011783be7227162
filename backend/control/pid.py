"""VCM-only PID with friction feedforward: the baseline that shows what the PZT buys.

On a plant with dry friction it ends stuck short or hunting by tenths of a micrometre to a few
micrometres (spec/stage.md); it is a comparison, not a product mode.
"""

from __future__ import annotations

from backend.control.estimator import RigidObserver
from backend.control.model import NominalModel

DT_S = 1e-3


class PidController:
    __slots__ = (
        "_integral",
        "_kd",
        "_ki",
        "_kp",
        "_model",
        "_observer",
        "mode",
        "pulse_amplitude_v",
        "pulse_width_s",
        "pulses",
        "target_m",
        "vcm_voltage_v",
    )

    def __init__(
        self,
        model: NominalModel | None = None,
        kp_v_per_m: float = 2.0e4,
        ki_v_per_m_s: float = 2.0e5,
        kd_v_s_per_m: float = 300.0,
    ) -> None:
        self._model = model or NominalModel.reference()
        m = self._model
        self._observer = RigidObserver(
            m.total_mass_kg, m.damping_ns_per_m, m.force_constant_n_per_a, DT_S, 200.0
        )
        self._kp, self._ki, self._kd = kp_v_per_m, ki_v_per_m_s, kd_v_s_per_m
        self._integral = 0.0
        self.mode = "idle"
        self.target_m = 0.0
        self.vcm_voltage_v = 0.0
        self.pulse_amplitude_v = 0.0
        self.pulse_width_s = 1e-3
        self.pulses = 0

    u_eq_v = 0.0
    delta_u_v = 0.0

    def reset(self, position_m: float) -> None:
        self._observer.reset(position_m)
        self.target_m = position_m

    def set_target(self, target_m: float, position_m: float, current_a: float) -> None:
        self.target_m = target_m
        self._integral = 0.0
        self.mode = "rough"

    def tick(self, position_m: float, current_a: float) -> None:
        obs = self._observer
        obs.update(position_m, current_a)
        m = self._model
        error = self.target_m - position_m
        v = obs.velocity
        direction = (1.0 if v > 0 else -1.0) if abs(v) > 1e-4 else (1.0 if error > 0 else -1.0)
        feedforward = (
            m.volts_for_force(direction * m.coulomb_friction_n) if abs(error) > 20e-9 else 0.0
        )
        u = self._kp * error + self._ki * self._integral - self._kd * v + feedforward
        limit = m.vcm_voltage_limit_v
        if -limit < u < limit:
            self._integral += error * DT_S
        self.vcm_voltage_v = min(max(u, -limit), limit)
        self.mode = "holding" if abs(error) <= 10e-9 else "rough"
