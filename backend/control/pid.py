"""VCM-only PID with friction feedforward: the baseline that shows what the PZT buys.

A fair baseline, not a straw man: it tracks the same quintic reference as the hybrid controller,
with the same observer and coil forcing, and gains placed for ~100 rad/s on the nominal plant.
On dry friction it ends stuck short or hunting by tenths of a micrometre to a few micrometres
(spec/stage.md); it is a comparison, not a product mode. It runs live like the others (jog and
stop included) so that the comparison can be made on a real stage too.
"""

from __future__ import annotations

from typing import Any

from backend.control.estimator import RigidObserver
from backend.control.forcing import CoilForcing
from backend.control.model import NominalModel
from backend.control.profile import Profile, QuinticProfile, RampProfile
from backend.hardware.stage import TICK_S
from backend.records import Mode

HOLD_TOLERANCE_M = 10e-9 * (1 + 1e-6)


class PidController:
    __slots__ = (
        "_dt",
        "_forcing",
        "_integral",
        "_kd",
        "_ki",
        "_kp",
        "_model",
        "_observer",
        "_profile",
        "_quintic",
        "_ramp",
        "_t",
        "mode",
        "pulse_amplitude_v",
        "pulse_width_s",
        "target_m",
        "vcm_voltage_v",
    )

    name = "pid"
    u_eq_v = 0.0
    delta_u_v = 0.0
    pulses = 0
    stalled = False
    breakaway_force_n = 0.0

    def __init__(
        self,
        model: NominalModel | None = None,
        bandwidth_rad_s: float = 100.0,
        dt_s: float = TICK_S,
    ) -> None:
        self._model = model or NominalModel.reference()
        m = self._model
        self._dt = dt_s
        self._observer = RigidObserver.kinematic(dt_s, 500.0)
        self._forcing = CoilForcing(m.coil_time_constant_s, 4e-3, dt_s)
        volts_per_newton = m.resistance_ohm / m.force_constant_n_per_a
        w = bandwidth_rad_s
        self._kp = m.total_mass_kg * w * w * volts_per_newton
        self._kd = 2.0 * m.total_mass_kg * w * volts_per_newton
        self._ki = self._kp * w / 5.0
        self._quintic = QuinticProfile()
        self._ramp = RampProfile()
        self._profile: Profile = self._quintic
        self._integral = 0.0
        self._t = 0.0
        self.mode = Mode.IDLE
        self.target_m = 0.0
        self.vcm_voltage_v = 0.0
        self.pulse_amplitude_v = 0.0
        self.pulse_width_s = 1e-3

    @property
    def reference_m(self) -> float:
        return self._profile.r if self.mode == Mode.ROUGH else self.target_m

    @property
    def velocity_m_per_s(self) -> float:
        return self._observer.velocity

    def learned(self) -> dict[str, float]:
        return {}  # it learns nothing online

    def adopt(self, learned: dict[str, float]) -> None:
        pass  # its friction feedforward is the model's

    def reset(self, position_m: float) -> None:
        self._observer.reset(position_m)
        self.target_m = position_m
        self.mode = Mode.IDLE
        self.vcm_voltage_v = 0.0

    def set_target(
        self, target_m: float, position_m: float, current_a: float, halt: bool = False
    ) -> None:
        self.target_m = target_m
        d = target_m - position_m
        duration = QuinticProfile.duration(d, 8e-3, 0.5, 0.02)
        self._quintic.plan(position_m, 0.0, target_m, duration)
        self._profile = self._quintic
        self._start(current_a)

    def jog(self, velocity_m_s: float, position_m: float, current_a: float) -> None:
        self._ramp.plan(position_m, 0.0, velocity_m_s, 0.5)
        self._profile = self._ramp
        self._start(current_a)

    def _start(self, current_a: float) -> None:
        self._forcing.reset(current_a * self._model.resistance_ohm)
        self._integral = 0.0
        self._t = 0.0
        self.mode = Mode.ROUGH

    def stop_point(self, max_decel_m_s2: float = 0.5) -> float:
        v = self._observer.velocity
        return self._observer.position + v * abs(v) / (2.0 * max_decel_m_s2)

    def halt_point(self, position_m: float) -> float:
        return position_m

    def tick(self, position_m: float, current_a: float) -> None:
        obs = self._observer
        obs.update(position_m, current_a)
        m = self._model
        prof = self._profile
        prof.sample(self._t)
        self._t += self._dt
        if prof is self._ramp:
            self.target_m = prof.r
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
            self._integral += error * self._dt
        self.vcm_voltage_v = min(max(u, -limit), limit)
        within = abs(self.target_m - position_m) <= HOLD_TOLERANCE_M
        self.mode = Mode.HOLDING if within and prof is not self._ramp else Mode.ROUGH

    def predict(self, out: Any, count: int) -> None:
        """The drive held: a PID has no model of what comes next."""
        out[0] = self.vcm_voltage_v
        for k in range(1, count):
            out[k] = self.vcm_voltage_v

    def cancel_pulse(self) -> None:
        """A PID fires no pulses."""

    def replan(self, position_m: float, current_a: float) -> None:
        if self.mode == Mode.ROUGH and self._profile is self._quintic:
            self.set_target(self.target_m, position_m, current_a)

    def resync(self, current_a: float) -> None:
        self._forcing.reset(current_a * self._model.resistance_ohm)
