"""Reference trajectories for the rough move: where the table should be at each instant.

Tracking a smooth reference instead of a step keeps the IVSC's error small, so its integral does
not wind up, and lets the move cross the Stribeck region (velocity-weakening friction, unstable to
regulate) quickly instead of crawling through it. Profiles are planned in place: no allocation.
"""

from __future__ import annotations

import math


class Profile:
    """Position, velocity, acceleration and jerk of the reference at time t since the plan."""

    __slots__ = ("a", "j", "r", "v")

    def __init__(self) -> None:
        self.r = self.v = self.a = self.j = 0.0

    def sample(self, t_s: float) -> None:
        raise NotImplementedError


class QuinticProfile(Profile):
    """Quintic from (x0, v0, a = 0) to (x1, 0, 0) in T: minimum jerk when v0 = 0."""

    __slots__ = ("_c", "_t", "_x1")

    def __init__(self) -> None:
        super().__init__()
        self._c = [0.0] * 6
        self._t = 0.0
        self._x1 = 0.0

    @staticmethod
    def duration(
        distance_m: float, max_speed_m_s: float, max_accel_m_s2: float, min_duration_s: float
    ) -> float:
        """Shortest T within the speed and acceleration limits of a rest-to-rest move."""
        d = abs(distance_m)
        return max(min_duration_s, 1.875 * d / max_speed_m_s, math.sqrt(5.774 * d / max_accel_m_s2))

    @property
    def duration_s(self) -> float:
        return self._t

    def plan(self, x0: float, v0: float, x1: float, duration_s: float) -> None:
        T = duration_s
        d = x1 - x0
        c = self._c
        c[0], c[1], c[2] = x0, v0, 0.0
        c[3] = (20.0 * d - 12.0 * v0 * T) / (2.0 * T**3)
        c[4] = (-30.0 * d + 16.0 * v0 * T) / (2.0 * T**4)
        c[5] = (12.0 * d - 6.0 * v0 * T) / (2.0 * T**5)
        self._t, self._x1 = T, x1
        self.sample(0.0)

    def sample(self, t_s: float) -> None:
        if t_s >= self._t:
            self.r, self.v, self.a, self.j = self._x1, 0.0, 0.0, 0.0
            return
        c = self._c
        t = max(t_s, 0.0)
        self.r = c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))))
        self.v = c[1] + t * (2.0 * c[2] + t * (3.0 * c[3] + t * (4.0 * c[4] + t * 5.0 * c[5])))
        self.a = 2.0 * c[2] + t * (6.0 * c[3] + t * (12.0 * c[4] + t * 20.0 * c[5]))
        self.j = 6.0 * c[3] + t * (24.0 * c[4] + t * 60.0 * c[5])


class TriplePoleProfile(Profile):
    """The step response of three poles at -lambda: the paper's IVSC closed loop as a reference."""

    __slots__ = ("_d", "_lam", "_r0")

    def __init__(self, pole_rad_s: float) -> None:
        super().__init__()
        self._r0, self._d, self._lam = 0.0, 0.0, pole_rad_s

    def plan(self, x0: float, x1: float) -> None:
        self._r0, self._d = x0, x1 - x0
        self.sample(0.0)

    def sample(self, t_s: float) -> None:
        lam, d = self._lam, self._d
        u = lam * max(t_s, 0.0)
        e = math.exp(-u)
        self.r = self._r0 + d * (1.0 - e * (1.0 + u + 0.5 * u * u))
        self.v = d * lam * e * 0.5 * u * u
        self.a = d * lam * lam * e * (u - 0.5 * u * u)
        self.j = d * lam**3 * e * (1.0 - 2.0 * u + 0.5 * u * u)


class RampProfile(Profile):
    """Constant velocity v reached from v0 under an acceleration limit: the continuous jog."""

    __slots__ = ("_accel", "_t_ramp", "_v", "_v0", "_x0")

    def __init__(self) -> None:
        super().__init__()
        self._x0 = self._v0 = self._v = self._t_ramp = 0.0
        self._accel = 1.0

    def plan(self, x0: float, v0: float, velocity_m_s: float, max_accel_m_s2: float) -> None:
        self._x0, self._v0, self._v = x0, v0, velocity_m_s
        dv = velocity_m_s - v0
        self._accel = max_accel_m_s2 if dv >= 0.0 else -max_accel_m_s2
        self._t_ramp = abs(dv) / max_accel_m_s2
        self.sample(0.0)

    def sample(self, t_s: float) -> None:
        t = max(t_s, 0.0)
        self.j = 0.0
        if t < self._t_ramp:
            self.a = self._accel
            self.v = self._v0 + self._accel * t
            self.r = self._x0 + self._v0 * t + 0.5 * self._accel * t * t
        else:
            tr = self._t_ramp
            self.a = 0.0
            self.v = self._v
            self.r = self._x0 + self._v0 * tr + 0.5 * self._accel * tr * tr + self._v * (t - tr)
