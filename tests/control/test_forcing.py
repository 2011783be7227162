"""Coil forcing: a lead on the VCM voltage that makes the coil current follow a wanted steady
voltage with the forcing time constant instead of the coil's L/R (26 ms on the reference stage).

The coil is simulated as L dI/dt = V - R I with the voltage held over each 1 ms sample (exact
zero-order-hold solution), the way the amplifier applies it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.control.forcing import CoilForcing

L_H, R_OHM, DT_S = 0.094, 3.657, 1e-3
TAU_L = L_H / R_OHM  # 25.7 ms


def coil_response(forcing_s: float | None, steady_v: float, n: int = 400) -> np.ndarray:
    """Coil current after each 1 ms sample, driven through CoilForcing (None: no forcing)."""
    f = CoilForcing(TAU_L, forcing_s, DT_S) if forcing_s is not None else None
    decay = math.exp(-DT_S / TAU_L)
    current, out = 0.0, np.empty(n)
    for k in range(n):
        volts = f.update(steady_v) if f is not None else steady_v
        current = current * decay + volts / R_OHM * (1.0 - decay)
        out[k] = current
    return out


def time_to_95_percent_s(current: np.ndarray, steady_v: float) -> float:
    return (int(np.argmax(current >= 0.95 * steady_v / R_OHM)) + 1) * DT_S


def test_without_forcing_the_current_takes_three_l_over_r() -> None:
    """The baseline the forcing is judged against: 95 % after 3 L/R = 77 ms."""
    current = coil_response(None, 2.0)
    assert time_to_95_percent_s(current, 2.0) == pytest.approx(3 * TAU_L, abs=1.5e-3)


@pytest.mark.parametrize("forcing_s", [4e-3, 8e-3])
def test_forcing_is_faster_than_the_coil_and_keeps_the_steady_current(forcing_s: float) -> None:
    current = coil_response(forcing_s, 2.0)
    t95 = time_to_95_percent_s(current, 2.0)
    assert t95 < 0.6 * 3 * TAU_L  # under 46 ms instead of 77 ms
    # no steady-state error: the lead has unit DC gain
    assert current[-1] == pytest.approx(2.0 / R_OHM, rel=1e-6)


@pytest.mark.parametrize("forcing_s", [4e-3, 8e-3])
def test_forcing_reaches_95_percent_in_about_three_forcing_time_constants(
    forcing_s: float,
) -> None:
    """The docstring's promise: the current follows with tau_f instead of L/R, so 95 % of
    steady_v / R after about 3 tau_f (12 ms for the hybrid tuning's 4 ms)."""
    current = coil_response(forcing_s, 2.0)
    assert time_to_95_percent_s(current, 2.0) <= 3 * forcing_s + 2 * DT_S


@pytest.mark.parametrize("forcing_s", [TAU_L, 2 * TAU_L, 1.0])
def test_forcing_no_faster_than_the_coil_passes_the_voltage_through(forcing_s: float) -> None:
    f = CoilForcing(TAU_L, forcing_s, DT_S)
    rng = np.random.default_rng(3)
    wanted = rng.uniform(-10.0, 10.0, 200)
    applied = np.array([f.update(float(v)) for v in wanted])
    np.testing.assert_allclose(applied, wanted, rtol=0, atol=1e-12)


def test_reset_starts_from_a_coil_already_carrying_the_current() -> None:
    """After reset(v) the same wanted voltage is applied as is: no kick on a steady coil."""
    f = CoilForcing(TAU_L, 4e-3, DT_S)
    f.reset(2.2)
    assert [f.update(2.2) for _ in range(3)] == pytest.approx([2.2] * 3, abs=1e-12)
    # a change from there kicks toward it, by more than the change itself
    assert f.update(3.2) > 3.2 + 1.0
