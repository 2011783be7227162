"""VCM-only PID with friction feedforward: the baseline that shows what the PZT buys.

A fair baseline, not a straw man: it tracks the same quintic reference as the hybrid controller,
with the same observer and coil forcing, and gains placed for ~100 rad/s on the nominal plant.
On dry friction it ends stuck short or hunting by tenths of a micrometre to a few micrometres
(spec/stage.md); it is a comparison, not a product mode.
"""

from __future__ import annotations

from backend.control.estimator import RigidObserver
from backend.control.forcing import CoilForcing
from backend.control.model import NominalModel
from backend.control.profile import QuinticProfile

DT_S = 1e-3


class PidController:
    __slots__ = (
        "_forcing",
        "_integral",
        "_kd",
        "_ki",
        "_kp",
        "_model",
        "_observer",
        "_profile",
        "_t",
        "mode",
        "pulse_amplitude_v",
        "pulse_width_s",
        "target_m",
        "vcm_voltage_v",
    )

    def __init__(self, model: NominalModel | None = None, bandwidth_rad_s: float = 100.0) -> None:
        self._model = model or NominalModel.reference()
        m = self._model
        self._observer = RigidObserver.kinematic(DT_S, 500.0)
        self._forcing = CoilForcing(m.coil_time_constant_s, 4e-3, DT_S)
        volts_per_newton = m.resistance_ohm / m.force_constant_n_per_a
        w = bandwidth_rad_s
        self._kp = m.total_mass_kg * w * w * volts_per_newton
        self._kd = 2.0 * m.total_mass_kg * w * volts_per_newton
        self._ki = self._kp * w / 5.0
        self._profile = QuinticProfile()
        self._integral = 0.0
        self._t = 0.0
        self.mode = "idle"
        self.target_m = 0.0
        self.vcm_voltage_v = 0.0
        self.pulse_amplitude_v = 0.0
        self.pulse_width_s = 1e-3

    u_eq_v = 0.0
    delta_u_v = 0.0
    pulses = 0

    def reset(self, position_m: float) -> None:
        self._observer.reset(position_m)
        self.target_m = position_m

    def set_target(self, target_m: float, position_m: float, current_a: float) -> None:
        self.target_m = target_m
        d = target_m - position_m
        self._profile.plan(position_m, 0.0, target_m, QuinticProfile.duration(d, 8e-3, 0.5, 0.02))
        self._forcing.reset(current_a * self._model.resistance_ohm)
        self._integral = 0.0
        self._t = 0.0
        self.mode = "rough"

    def tick(self, position_m: float, current_a: float) -> None:
        obs = self._observer
        obs.update(position_m, current_a)
        m = self._model
        prof = self._profile
        prof.sample(self._t)
        self._t += DT_S
        error = prof.r - position_m
        v_err = prof.v - obs.velocity
        moving = prof.v if prof.v != 0.0 else error
        direction = 1.0 if moving > 0.0 else -1.0
        friction = direction * m.coulomb_friction_n if abs(error) > 20e-9 or prof.v != 0.0 else 0.0
        steady = (
            m.volts_for_force(friction + m.total_mass_kg * prof.a)
            + self._kp * error
            + self._ki * self._integral
            + self._kd * v_err
        )
        limit = m.vcm_voltage_limit_v
        u = self._forcing.update(steady)
        if -limit < u < limit:
            self._integral += error * DT_S
        self.vcm_voltage_v = min(max(u, -limit), limit)
        self.mode = "holding" if abs(self.target_m - position_m) <= 10e-9 else "rough"
