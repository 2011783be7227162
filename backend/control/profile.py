"""Reference trajectories for the rough move: where the table should be at each instant.

Tracking a smooth reference instead of a step keeps the IVSC's error small, so its integral does
not wind up while the table sticks before breakaway, and lets the move pass through the Stribeck
region (velocity-weakening friction, unstable to regulate) quickly instead of crawling through it.
"""

from __future__ import annotations

import math


class Profile:
    """Position, velocity, acceleration and jerk of the reference at time t since the move began."""

    __slots__ = ("a", "j", "r", "v")

    def __init__(self) -> None:
        self.r = self.v = self.a = self.j = 0.0

    def sample(self, t_s: float) -> None:
        raise NotImplementedError


class QuinticProfile(Profile):
    """Minimum-jerk move of duration T: r = r0 + D (10 s^3 - 15 s^4 + 6 s^5), s = t / T."""

    __slots__ = ("_d", "_r0", "_t")

    def __init__(
        self,
        start_m: float,
        target_m: float,
        max_speed_m_s: float,
        max_accel_m_s2: float,
        min_duration_s: float,
    ) -> None:
        super().__init__()
        d = target_m - start_m
        self._r0, self._d = start_m, d
        self._t = max(
            min_duration_s,
            1.875 * abs(d) / max_speed_m_s,
            math.sqrt(5.774 * abs(d) / max_accel_m_s2),
        )
        self.r = start_m

    @property
    def duration_s(self) -> float:
        return self._t

    def sample(self, t_s: float) -> None:
        T, d = self._t, self._d
        if t_s >= T:
            self.r, self.v, self.a, self.j = self._r0 + d, 0.0, 0.0, 0.0
            return
        s = max(t_s, 0.0) / T
        s2 = s * s
        self.r = self._r0 + d * s2 * s * (10.0 - 15.0 * s + 6.0 * s2)
        self.v = d / T * s2 * (30.0 - 60.0 * s + 30.0 * s2)
        self.a = d / (T * T) * s * (60.0 - 180.0 * s + 120.0 * s2)
        self.j = d / (T * T * T) * (60.0 - 360.0 * s + 360.0 * s2)


class TriplePoleProfile(Profile):
    """The step response of three poles at -lambda: the paper's IVSC closed loop as a reference."""

    __slots__ = ("_d", "_lam", "_r0")

    def __init__(self, start_m: float, target_m: float, pole_rad_s: float) -> None:
        super().__init__()
        self._r0, self._d, self._lam = start_m, target_m - start_m, pole_rad_s
        self.r = start_m

    def sample(self, t_s: float) -> None:
        lam, d = self._lam, self._d
        u = lam * max(t_s, 0.0)
        e = math.exp(-u)
        self.r = self._r0 + d * (1.0 - e * (1.0 + u + 0.5 * u * u))
        self.v = d * lam * e * 0.5 * u * u
        self.a = d * lam * lam * e * (u - 0.5 * u * u)
        self.j = d * lam**3 * e * (1.0 - 2.0 * u + 0.5 * u * u)
