"""The kinematic observer: velocity from the quantized gap sensor alone (10 nm counts), at the
bandwidths the tunings use (paper 150 rad/s, hybrid 500 rad/s), sampled at 1 kHz."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.control.estimator import RigidObserver

DT_S, COUNT_M = 1e-3, 10e-9


def error_transition_matrix(observer: RigidObserver) -> np.ndarray:
    """The observer's one-sample map of (position, velocity, acceleration) at a zero reading:
    the error dynamics, built column by column from unit states."""
    out = np.empty((3, 3))
    for i in range(3):
        unit = np.zeros(3)
        unit[i] = 1.0
        observer.position, observer.velocity, observer.disturbance = (float(u) for u in unit)
        observer.update(0.0, 0.0)
        out[:, i] = observer.position, observer.velocity, observer.disturbance
    return out


@pytest.mark.parametrize(("bandwidth", "bound_um_s"), [(150.0, 20.0), (500.0, 8.0)])
def test_velocity_on_a_smooth_quantized_trajectory(bandwidth: float, bound_um_s: float) -> None:
    """A 50 um, 2 Hz sine (628 um/s peak) read through 10 nm counts: after the start-up the
    velocity error stays within a few um/s (under 3 % of the peak at 150 rad/s, where the lag
    behind the sine's jerk dominates; 1.3 % at 500, where the quantization does)."""
    obs = RigidObserver.kinematic(DT_S, bandwidth)
    t = np.arange(3000) * DT_S
    w = 2 * math.pi * 2.0
    x = 100e-6 + 50e-6 * np.sin(w * t)
    v = 50e-6 * w * np.cos(w * t)
    y = np.round(x / COUNT_M) * COUNT_M
    obs.reset(float(y[0]))
    errors = []
    for k in range(t.size - 1):
        obs.update(float(y[k]), 0.0)  # corrects with sample k, predicts to sample k + 1
        errors.append(obs.velocity - v[k + 1])
    assert np.abs(np.array(errors[200:])).max() < bound_um_s * 1e-6


@pytest.mark.parametrize(("bandwidth", "within_0p1_percent_ms"), [(150.0, 160), (500.0, 60)])
def test_estimate_converges_on_a_constant_velocity_without_noise(
    bandwidth: float, within_0p1_percent_ms: int
) -> None:
    """Started at rest while the table moves at 2 mm/s: the error vanishes (the model holds
    constant velocity exactly), within 0.1 % after tens of ms and to 1e-9 of it after 300 ms."""
    obs = RigidObserver.kinematic(DT_S, bandwidth)
    obs.reset(0.0)
    v0 = 2e-3
    errors = []
    for k in range(300):
        obs.update(v0 * k * DT_S, 0.0)
        errors.append(abs(obs.velocity - v0))
    assert errors[0] > 0.5 * v0  # it did start wrong
    assert max(errors[within_0p1_percent_ms:]) < 1e-3 * v0
    assert errors[-1] < 1e-9 * v0
    # position prediction for the next sample is exact as well
    assert obs.position == pytest.approx(v0 * 300 * DT_S, abs=1e-15)


@pytest.mark.parametrize("bandwidth", [150.0, 500.0])
def test_observer_error_dynamics_are_stable_and_real_time_sized(bandwidth: float) -> None:
    """All error poles inside the unit circle, and no slower than the bandwidth / 4."""
    obs = RigidObserver.kinematic(DT_S, bandwidth)
    poles = np.linalg.eigvals(error_transition_matrix(obs))
    assert np.abs(poles).max() < math.exp(-0.25 * bandwidth * DT_S)


@pytest.mark.parametrize("bandwidth", [150.0, 500.0])
def test_observer_error_poles_sit_at_the_designed_triple_pole(bandwidth: float) -> None:
    """The docstring's design: the error dynamics A (I - L C) have a triple pole at
    exp(-bandwidth dt). Characteristic polynomial compared coefficient by coefficient (a triple
    root itself is ill-conditioned)."""
    obs = RigidObserver.kinematic(DT_S, bandwidth)
    pole = math.exp(-bandwidth * DT_S)
    np.testing.assert_allclose(
        np.poly(error_transition_matrix(obs)), np.poly([pole] * 3), rtol=0, atol=1e-9
    )
