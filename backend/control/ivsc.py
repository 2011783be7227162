"""Integral variable structure control of the VCM (paper Sec. IV.A; spec/control.md).

Written on the tracking errors e_i = x_i - r^(i-1) of a reference trajectory: sliding surface
sigma = c1 e1 + c2 e2 + e3 - K_I z with dz/dt = r - x1. On sigma = 0 the error obeys
e1''' + c2 e1'' + c1 e1' + K_I e1 = 0: three poles at -lambda, no steady-state error. The
equivalent control (the reference's jerk as feedforward, plus the Stribeck friction estimate)
holds the state on the surface; a saturated supervisor term -K_sw sat(sigma / phi) covers model
mismatch without chattering. With a step reference this is the paper's law exactly.
"""

from __future__ import annotations

from backend.control.forcing import CoilForcing
from backend.control.model import NominalModel


class Ivsc:
    __slots__ = (
        "_a2",
        "_a3",
        "_b",
        "_c1",
        "_c2",
        "_dt",
        "_forcing",
        "_k_sw",
        "_ki",
        "_model",
        "_phi",
        "_r_over_kv",
        "_u_max",
        "_v_moving",
        "delta_u",
        "halting",
        "move_sign",
        "sigma",
        "u",
        "u_eq",
        "z",
    )

    def __init__(
        self,
        model: NominalModel,
        pole_rad_s: float,
        switching_gain_v: float,
        boundary_layer: float,
        dt_s: float,
        forcing_time_constant_s: float,
    ) -> None:
        lam = pole_rad_s
        self._c1 = 3.0 * lam * lam
        self._c2 = 3.0 * lam
        self._ki = lam**3
        self._a2, self._a3, self._b = model.a2, model.a3, model.b
        self._r_over_kv = model.resistance_ohm / model.force_constant_n_per_a
        self._k_sw = switching_gain_v
        self._phi = boundary_layer
        self._dt = dt_s
        self._u_max = model.vcm_voltage_limit_v
        self._model = model
        self._v_moving = 0.2 * model.stribeck_velocity_m_per_s
        # The friction feedforward is a force: send it through a lead that cancels the coil's
        # L/R lag (forcing), so the current reaches breakaway in milliseconds, not 3 L/R.
        self._forcing = CoilForcing(model.coil_time_constant_s, forcing_time_constant_s, dt_s)
        self.move_sign = 1.0
        self.halting = False  # a stop: see update
        self.z = 0.0
        self.sigma = 0.0
        self.u = 0.0
        self.u_eq = 0.0
        self.delta_u = 0.0

    def start(
        self,
        e1: float,
        e2: float,
        e3: float,
        move_sign: float,
        current_a: float,
        halting: bool = False,
    ) -> None:
        """Set the integral so the state starts on the surface: no reaching phase, no kick."""
        self.z = (self._c1 * e1 + self._c2 * e2 + e3) / self._ki
        self.move_sign = move_sign
        self.halting = halting
        self._forcing.reset(current_a * self._model.resistance_ohm)

    def resync(self, current_a: float) -> None:
        """The friction feedforward's coil forcing from the current measured now."""
        self._forcing.reset(current_a * self._model.resistance_ohm)

    def feedforward(self, r_v: float, r_a: float, r_j: float) -> float:
        """The steady drive on the reference itself (no tracking error): eq. 9 inverted along
        the reference, with the Stribeck friction at its speed, without the coil forcing's
        transient. The prediction of the drive for ticks whose readings have not come."""
        # Friction is fed forward only while the reference moves: at rest a friction push is
        # a breakaway, which only feedback may decide.
        friction_v = 0.0
        if abs(r_v) > self._v_moving:
            direction = 1.0 if r_v > 0.0 else -1.0
            friction_v = self._r_over_kv * direction * self._model.stribeck(abs(r_v))
        return (self._a2 * r_v + self._a3 * r_a + r_j) / self._b + friction_v

    def update(
        self, r: float, r_v: float, r_a: float, r_j: float, x1: float, x2: float, x3: float
    ) -> float:
        """One 1 ms step toward the reference (position, velocity, acceleration, jerk)."""
        e2, e3 = x2 - r_v, x3 - r_a
        error = r - x1
        self.sigma = -self._c1 * error + self._c2 * e2 + e3 - self._ki * self.z
        # Friction opposes the motion; at rest the table is about to move the way it is pushed.
        if abs(r_v) > self._v_moving:
            # The reference moves: friction opposes that motion. The estimated velocity would
            # flip the feedforward at every small oscillation of a stick-slip table.
            direction = 1.0 if r_v > 0.0 else -1.0
        elif abs(x2) > self._v_moving:
            # A halt lets friction brake the table toward its rest: cancelling it kept a table
            # stopped in mid-slip sliding (the push, sped up by the coil forcing, took the drive
            # to 10 V). A move's end keeps it, or the table creeps into its target.
            direction = 0.0 if self.halting else (1.0 if x2 > 0.0 else -1.0)
        elif error != 0.0 and abs(error) > 1e-6:
            direction = 1.0 if error > 0.0 else -1.0
        else:
            direction = self.move_sign
        v_ff = self._r_over_kv * direction * self._model.stribeck(abs(x2))
        forced = self._forcing.update(v_ff)
        u_eq = (
            self._a2 * x2 + self._a3 * x3 + r_j - self._c1 * e2 - self._c2 * e3 + self._ki * error
        ) / self._b + forced
        s = self.sigma / self._phi
        delta_u = -self._k_sw * (s if -1.0 < s < 1.0 else (1.0 if s > 0.0 else -1.0))
        u = u_eq + delta_u
        saturated = u > self._u_max or u < -self._u_max
        u = min(max(u, -self._u_max), self._u_max)
        # Conditional integration: the integral does not wind up while the drive is saturated.
        if not saturated or (u > 0.0) != (error > 0.0):
            self.z += error * self._dt
        self.u, self.u_eq, self.delta_u = u, u_eq, delta_u
        return u
