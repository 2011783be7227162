"""The VCM alone on the identification bench: exact ZOH steps against an ODE solver and the
analytic steady state, the electronics it shares with the stage, and determinism."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sim import StageParams
from sim.vcm_alone import VcmAlone, vcm_alone_model

# paper Table 1, typed in
m, c, L, R, K_v, K_m = 0.063, 1.778, 0.094, 3.657, 4.029, 4.029
QUIET = StageParams.reference().replace(sensor_noise_m=0.0, current_noise_a=0.0)


def test_model_is_the_paper_equations() -> None:
    a, b = vcm_alone_model(StageParams.reference())
    x = np.array([1e-3, 0.05, 0.3])
    v = 2.0
    xi_ddot = (K_v * x[2] - c * x[1]) / m
    i_dot = (v - R * x[2] - K_m * x[1]) / L
    np.testing.assert_allclose(a @ x + b * v, [x[1], xi_ddot, i_dot], rtol=1e-12)


def test_zoh_steps_match_an_ode_solver() -> None:
    bench = VcmAlone(QUIET, dt_s=1e-3)
    a, b = vcm_alone_model(QUIET)
    x = np.zeros(3)
    volts = 3.0 * np.sin(2 * np.pi * 15.0 * np.arange(200) * 1e-3) + 1.0
    for k, command in enumerate(volts):
        applied = bench.set_vcm_voltage(command)
        bench.step()
        sol = solve_ivp(
            lambda _t, s, u=applied: a @ s + b * u,
            (k * 1e-3, (k + 1) * 1e-3),
            x,
            method="DOP853",
            rtol=1e-12,
            atol=1e-15,
        )
        x = sol.y[:, -1]
    np.testing.assert_allclose(bench.true_state, x, rtol=1e-8, atol=1e-13)
    assert bench.time_s == pytest.approx(0.2)


def test_constant_voltage_reaches_the_analytic_terminal_velocity() -> None:
    bench = VcmAlone(QUIET, dt_s=1e-3)
    volts = bench.set_vcm_voltage(1.0)
    for _ in range(2000):
        bench.step()
    _, velocity, current = bench.true_state
    denominator = R * c + K_v * K_m
    assert velocity == pytest.approx(volts * K_v / denominator, rel=1e-9)
    assert current == pytest.approx(volts * c / denominator, rel=1e-9)


def test_drive_and_readings_go_through_the_stage_electronics() -> None:
    bench = VcmAlone(QUIET)
    lsb = 20.0 / 2**16
    assert bench.set_vcm_voltage(1.00001) == pytest.approx(round(1.00001 / lsb) * lsb)
    assert bench.set_vcm_voltage(50.0) == pytest.approx(10.0 - lsb)
    bench.set_vcm_voltage(0.02)
    for _ in range(300):
        bench.step()
    reading = bench.read()
    xi, _, current = bench.true_state
    assert reading.position_m == pytest.approx(round(xi / 10e-9) * 10e-9, abs=1e-15)
    assert reading.coil_current_a == pytest.approx(round(current / 5e-3) * 5e-3, abs=1e-15)
    assert abs(reading.position_m - xi) <= 5e-9 + 1e-15
    assert not reading.out_of_range


def test_reading_saturates_and_flags_outside_the_sensor_range() -> None:
    bench = VcmAlone(QUIET, sensor_half_range_m=1e-3)
    record = bench.run(np.full(500, 2.0))  # about 0.35 m/s: leaves +/-1 mm within 10 ms
    assert record.out_of_range[-1]
    assert record.position_m[-1] == pytest.approx(1e-3)
    assert bench.true_state[0] > 1e-3


def test_noise_is_seeded_and_present() -> None:
    params = StageParams.reference().replace(current_noise_a=2e-3)
    volts = np.sin(np.arange(400) * 0.05)
    first = VcmAlone(params, seed=7).run(volts)
    again = VcmAlone(params, seed=7).run(volts)
    other = VcmAlone(params, seed=8).run(volts)
    np.testing.assert_array_equal(first.position_m, again.position_m)
    np.testing.assert_array_equal(first.coil_current_a, again.coil_current_a)
    assert not np.array_equal(first.coil_current_a, other.coil_current_a)
    assert not np.array_equal(first.position_m, other.position_m)


def test_current_limit_is_recorded() -> None:
    low_r = QUIET.replace(coil_resistance_ohm=0.5, back_emf_constant_vs_per_m=0.1)
    bench = VcmAlone(low_r)
    bench.run(np.full(200, 9.0))  # 18 A into a stalled-free coil of 0.5 ohm
    assert bench.current_limit_exceeded


@pytest.mark.parametrize(
    "kwargs", [{"dt_s": 0.0}, {"dt_s": float("nan")}, {"sensor_half_range_m": -1.0}]
)
def test_bad_construction_is_refused(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        VcmAlone(QUIET, **kwargs)
