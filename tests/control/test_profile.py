"""Reference trajectories of the rough move: the quintic lands exactly on the target at rest and
never asks for more speed or acceleration than its limits; the triple pole is the step response of
three poles at -lambda."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from backend.control.profile import QuinticProfile, TriplePoleProfile

HYBRID_SPEED_M_S, HYBRID_ACCEL_M_S2 = 8e-3, 0.5  # tunings.HYBRID.rough


def sampled(profile: QuinticProfile | TriplePoleProfile, t_s: np.ndarray) -> np.ndarray:
    """Columns r, v, a, j at each instant."""
    out = np.empty((t_s.size, 4))
    for k, t in enumerate(t_s):
        profile.sample(float(t))
        out[k] = profile.r, profile.v, profile.a, profile.j
    return out


@pytest.mark.parametrize(
    ("x0", "v0", "x1", "duration_s"),
    [
        (0.0, 0.0, 450e-6, 0.106),
        (450e-6, 0.0, 200e-6, 0.059),
        (100e-6, 2e-3, 130e-6, 0.03),  # a table already sliding toward the target
        (300e-6, 0.0, 300.01e-6, 0.02),  # one sensor count
    ],
)
def test_quintic_boundary_conditions_are_exact(
    x0: float, v0: float, x1: float, duration_s: float
) -> None:
    q = QuinticProfile()
    q.plan(x0, v0, x1, duration_s)
    # plan() leaves the profile at t = 0
    assert (q.r, q.v, q.a) == (pytest.approx(x0, abs=1e-18), pytest.approx(v0), 0.0)
    assert q.duration_s == duration_s
    # just before the end the polynomial itself lands on the target, at rest, without a jump
    q.sample(duration_s * (1.0 - 1e-9))
    assert q.r == pytest.approx(x1, abs=1e-15)  # femtometres
    assert abs(q.v) < 1e-12
    assert abs(q.a) < 1e-6
    # at and after the end: exactly the target, at rest
    for t in (duration_s, duration_s + 1.0):
        q.sample(t)
        assert (q.r, q.v, q.a, q.j) == (x1, 0.0, 0.0, 0.0)
    # before the start it holds the start
    q.sample(-1.0)
    assert q.r == pytest.approx(x0, abs=1e-18)


def test_quintic_derivatives_are_consistent() -> None:
    """v, a and j are the time derivatives of r (central differences, 10 us)."""
    q = QuinticProfile()
    q.plan(20e-6, 1e-3, 400e-6, 0.12)
    h = 1e-5
    t = np.linspace(0.005, 0.115, 23)
    mid, ahead, behind = sampled(q, t), sampled(q, t + h), sampled(q, t - h)
    deriv = (ahead - behind) / (2 * h)
    np.testing.assert_allclose(deriv[:, 0], mid[:, 1], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(deriv[:, 1], mid[:, 2], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(deriv[:, 2], mid[:, 3], rtol=1e-6, atol=1e-3)


@pytest.mark.parametrize("distance_m", [1e-6, 10e-6, 60e-6, 250e-6, -250e-6, 450e-6, 485e-6])
def test_quintic_duration_respects_the_speed_and_acceleration_limits(distance_m: float) -> None:
    duration = QuinticProfile.duration(distance_m, HYBRID_SPEED_M_S, HYBRID_ACCEL_M_S2, 0.02)
    q = QuinticProfile()
    q.plan(0.0, 0.0, distance_m, duration)
    rvaj = sampled(q, np.linspace(0.0, duration, 4001))
    peak_v, peak_a = np.abs(rvaj[:, 1]).max(), np.abs(rvaj[:, 2]).max()
    assert peak_v <= HYBRID_SPEED_M_S * (1 + 1e-6)
    assert peak_a <= HYBRID_ACCEL_M_S2 * (1 + 1e-6)
    # the shortest such move: one limit is reached (within 0.1 %) unless the minimum duration rules
    if duration > 0.02:
        assert max(peak_v / HYBRID_SPEED_M_S, peak_a / HYBRID_ACCEL_M_S2) > 0.999
    else:
        assert duration == 0.02


def test_quintic_durations_of_the_paper_moves() -> None:
    """450 um: speed-limited, 1.875 d / v_max = 105.5 ms; 1 um: acceleration-limited would be
    3.4 ms, so the 20 ms minimum applies."""
    assert QuinticProfile.duration(450e-6, 8e-3, 0.5, 0.02) == pytest.approx(0.10547, abs=1e-5)
    assert QuinticProfile.duration(-250e-6, 8e-3, 0.5, 0.02) == pytest.approx(0.05859, abs=1e-5)
    assert QuinticProfile.duration(1e-6, 8e-3, 0.5, 0.02) == 0.02
    # acceleration-limited: sqrt(5.774 d / a_max)
    assert QuinticProfile.duration(100e-6, 8e-3, 0.5, 0.02) == pytest.approx(0.03398, abs=1e-5)


@pytest.mark.parametrize(("lam", "x0", "x1"), [(8.0, 0.0, 450e-6), (20.0, 450e-6, 200e-6)])
def test_triple_pole_profile_is_the_step_response_of_three_poles(
    lam: float, x0: float, x1: float
) -> None:
    """Compared with the state-space solution of x''' + 3 lam x'' + 3 lam^2 x' + lam^3 x =
    lam^3 x1 from rest at x0 (matrix exponential), and with its own closed form at t = 1/lam."""
    p = TriplePoleProfile(lam)
    p.plan(x0, x1)
    assert (p.r, p.v, p.a) == (x0, 0.0, 0.0)
    assert p.j == pytest.approx(lam**3 * (x1 - x0))  # the step enters as jerk
    a = np.array([[0.0, 1, 0], [0, 0, 1], [-(lam**3), -3 * lam**2, -3 * lam]])
    t = np.linspace(0.0, 8.0 / lam, 41)
    got = sampled(p, t)
    for k, tk in enumerate(t):
        e = expm(a * tk) @ np.array([x0 - x1, 0.0, 0.0])  # error state decays to zero
        want = np.array([x1 + e[0], e[1], e[2], a[2] @ e])
        np.testing.assert_allclose(got[k], want, rtol=1e-9, atol=1e-15 * lam**3)
    p.sample(1.0 / lam)
    assert p.r == pytest.approx(x0 + (x1 - x0) * (1 - 2.5 / np.e), rel=1e-12)
    # it approaches from one side: never past the target
    assert np.all((got[:, 0] - x1) * np.sign(x1 - x0) <= 0.0)
