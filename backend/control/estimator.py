"""Velocity, acceleration and friction estimate from what the hardware gives: the quantized gap
sensor and the measured coil current.

A discrete observer on the rigid model (shaft and table together, mass M_t):
    M_t dv/dt = K_v I - c_t v + M_t d,   d: unknown acceleration (friction), modelled as constant.
The measured current drives the model, so the estimate needs no differentiation of the reading;
the observer gains place its error dynamics at a chosen bandwidth.

`RigidObserver.kinematic` drops the force model (d is then the acceleration itself). On a table
held by static friction the force model predicts motion that does not happen, and the estimate
runs away from the reading until the disturbance catches up; the kinematic form cannot be fooled.
"""

from __future__ import annotations

import math

import numpy as np


class RigidObserver:
    """x_hat = (position, velocity, disturbance acceleration), updated once per sample."""

    __slots__ = (
        "_a0",
        "_a1",
        "_c_over_m",
        "_dt",
        "_kv_over_m",
        "_l0",
        "_l1",
        "_l2",
        "disturbance",
        "position",
        "velocity",
    )

    def __init__(
        self,
        total_mass_kg: float,
        damping_ns_per_m: float,
        force_constant_n_per_a: float,
        dt_s: float,
        bandwidth_rad_s: float,
    ) -> None:
        self._dt = dt_s
        self._kv_over_m = force_constant_n_per_a / total_mass_kg
        self._c_over_m = damping_ns_per_m / total_mass_kg
        # Error dynamics of the predictor-corrector form: triple pole at exp(-bandwidth dt).
        a = np.array([[1.0, dt_s, 0.5 * dt_s**2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
        c = np.array([[1.0, 0.0, 0.0]])
        pole = math.exp(-bandwidth_rad_s * dt_s)
        gains = _observer_gains(a, c, pole)
        self._l0, self._l1, self._l2 = (float(g) for g in gains)
        self._a0 = 0.5 * dt_s * dt_s
        self._a1 = dt_s
        self.position = 0.0
        self.velocity = 0.0
        self.disturbance = 0.0

    @classmethod
    def kinematic(cls, dt_s: float, bandwidth_rad_s: float) -> RigidObserver:
        """Position, velocity and acceleration from the reading alone."""
        return cls(1.0, 0.0, 0.0, dt_s, bandwidth_rad_s)

    def reset(self, position_m: float) -> None:
        self.position = position_m
        self.velocity = 0.0
        self.disturbance = 0.0

    def acceleration(self, current_a: float) -> float:
        """Estimated table acceleration (m/s^2) at the given coil current."""
        return self._kv_over_m * current_a - self._c_over_m * self.velocity + self.disturbance

    def update(self, position_m: float, current_a: float) -> None:
        """Correct with this sample's reading, then predict to the next sample."""
        innovation = position_m - self.position
        self.position += self._l0 * innovation
        self.velocity += self._l1 * innovation
        self.disturbance += self._l2 * innovation
        acc = self.acceleration(current_a)
        self.position += self._a1 * self.velocity + self._a0 * acc
        self.velocity += self._a1 * acc


def _observer_gains(a: np.ndarray, c: np.ndarray, pole: float) -> np.ndarray:
    """Gains L of the filter form x+ = x + L (y - C x) followed by x = A x, placing the poles of
    A (I - L C) all at `pole` (Ackermann on the dual system)."""
    n = a.shape[0]
    # Characteristic polynomial (z - pole)^n evaluated at A.
    coeffs = np.poly(np.full(n, pole))
    phi = np.zeros_like(a)
    for k, ck in enumerate(coeffs):
        phi += ck * np.linalg.matrix_power(a, n - k)
    # A (I - L C) = A - (A L) C... written as A - L' (C A) with L' = A L: Ackermann on the
    # pair (A, C A) gives L' directly, and the correction L of the filter form is L'.
    obs = np.vstack([c @ np.linalg.matrix_power(a, k + 1) for k in range(n)])
    e_n = np.zeros(n)
    e_n[-1] = 1.0
    gains: np.ndarray = phi @ np.linalg.solve(obs, e_n)
    return gains
