"""SimStage as a user drives it: presliding hold, breakaway, PZT steps, pulses, time."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from sim import PulseBusyError, SimStage, StageParams

X_TABLE, X_DOT, Z, I_COIL = 2, 3, 4, 5
VCM_LSB_V = 20.0 / 65536


def thrust_volts(thrust_n: float) -> float:
    """VCM voltage for a steady thrust at standstill: F = K_v V / R (stage.md values)."""
    return thrust_n / 4.029 * 3.657


def pzt_step_nm(
    amplitude_v: float, thrust_n: float, params: StageParams | None = None, width_s: float = 2e-3
) -> float:
    """Table motion from one PZT pulse under a steady thrust, after the ringing has died."""
    stage = SimStage(params)
    stage.set_vcm_voltage(thrust_volts(thrust_n))
    stage.advance(0.3)  # the coil current settles (L / R = 26 ms)
    before = stage.true_position_m
    stage.fire_pzt_pulse(amplitude_v, width_s)
    stage.advance(0.1)
    return (stage.true_position_m - before) * 1e9


# --- Presliding hold ----------------------------------------------------------------------------


def test_thrust_below_coulomb_holds_the_table_in_presliding() -> None:
    stage = SimStage()
    volts = stage.set_vcm_voltage(thrust_volts(2.2))
    thrust = 4.029 * volts / 3.657  # what the DAC really gives
    assert thrust == pytest.approx(2.2, rel=1e-3)
    stage.advance(1.0)
    at_1s = stage.true_state
    stage.advance(9.0)
    at_10s = stage.true_state
    # deflection F / sigma0 = 1.467 um, all of it in the bristles
    assert at_1s[X_TABLE] == pytest.approx(thrust / 1.5e6, rel=1e-4)
    assert at_1s[Z] == pytest.approx(at_1s[X_TABLE], rel=1e-6)
    assert abs(at_10s[X_TABLE] - at_1s[X_TABLE]) < 0.01e-9  # no drift over 9 s
    assert abs(at_10s[X_DOT]) < 1e-12
    reading = stage.read()
    assert reading.position_m == pytest.approx(thrust / 1.5e6, abs=20e-9)
    assert reading.coil_current_a == pytest.approx(2.2 / 4.029, abs=5e-3)
    assert not reading.out_of_range


def test_lugre_option_creeps_under_the_same_hold() -> None:
    """The reason stage.md picks elasto-plastic: LuGre drifts under a constant bias force."""
    stage = SimStage(StageParams.reference().replace(friction_model="lugre"))
    stage.set_vcm_voltage(thrust_volts(2.2))
    stage.advance(1.0)
    at_1s = stage.true_position_m
    stage.advance(9.0)
    drift = stage.true_position_m - at_1s
    assert 20e-9 < drift < 1e-6  # tens of nm of creep where elasto-plastic holds to < 0.01 nm
    assert at_1s > 1.5 * 2.2 / 1.5e6  # it already slid past the elastic deflection


# --- Breakaway and sliding ----------------------------------------------------------------------


def steady_sliding_velocity(volts: float) -> float:
    """Force balance at steady sliding (stage.md): shaft and table move together at v,
    I = (V - K_m v) / R, z = g(v) / sigma0 so dz/dt = 0 and F_t = g(v) + sigma2 v, and
    K_v I = c v + F_t."""

    def balance(v: float) -> float:
        g = 2.5 + 0.5 * math.exp(-((v / 1e-3) ** 2))
        return 4.029 * (volts - 4.029 * v) / 3.657 - 1.778 * v - g - 0.4 * v

    return brentq(balance, 1e-6, 10.0)


@pytest.mark.parametrize("thrust_n", [3.3, 5.0])
def test_thrust_above_static_friction_breaks_away_at_the_force_balance_speed(
    thrust_n: float,
) -> None:
    stage = SimStage()
    volts = stage.set_vcm_voltage(thrust_volts(thrust_n))
    v_expected = steady_sliding_velocity(volts)
    # roughly (F_v - F_c) / (c + sigma2 + K_v K_m / R): 0.121 m/s at 3.3 N
    assert v_expected == pytest.approx(
        (thrust_n - 2.5) / (1.778 + 0.4 + 4.029**2 / 3.657), rel=1e-3
    )
    stage.advance(1.5)  # slowest time constant (m + M) / 6.6 N s/m = 0.14 s
    a = stage.true_state
    stage.advance(0.1)
    b = stage.true_state
    assert (b[X_TABLE] - a[X_TABLE]) / 0.1 == pytest.approx(v_expected, rel=1e-3)
    assert b[X_DOT] == pytest.approx(v_expected, rel=1e-3)
    assert b[1] == pytest.approx(v_expected, rel=1e-3)  # the shaft moves with it
    assert b[I_COIL] == pytest.approx((volts - 4.029 * v_expected) / 3.657, rel=1e-3)
    assert b[Z] == pytest.approx(2.5 / 1.5e6, rel=1e-3)  # bristles at z_ss = F_c / sigma0
    assert stage.read().out_of_range  # tens of cm beyond the 500 um sensor


def test_breakaway_lies_between_hold_and_static_friction() -> None:
    held, slid = SimStage(), SimStage()
    held.set_vcm_voltage(thrust_volts(2.2))
    slid.set_vcm_voltage(thrust_volts(3.2))
    held.advance(0.5)
    slid.advance(0.5)
    assert held.true_position_m < 2e-6
    assert slid.true_position_m > 1e-3


# --- PZT steps (stage.md feasibility table) -----------------------------------------------------

FEASIBILITY_NM = {10.0: 13.0, 20.0: 117.0, 50.0: 570.0, 100.0: 1900.0}


def test_pzt_step_grows_with_amplitude_and_matches_the_feasibility_table() -> None:
    steps = {a: pzt_step_nm(a, 2.2) for a in (5.0, *FEASIBILITY_NM)}
    assert abs(steps[5.0]) < 2.0  # below threshold: about 0
    for amplitude, expected in FEASIBILITY_NM.items():
        assert expected / 2 < steps[amplitude] < expected * 2, (amplitude, steps[amplitude])
    values = [steps[a] for a in sorted(steps)]
    assert all(b > 2 * a for a, b in itertools.pairwise(values[1:]))


@pytest.mark.parametrize(("amplitude_v", "expected_nm"), [(10.0, -24.0), (100.0, -2300.0)])
def test_backward_thrust_reverses_the_step(amplitude_v: float, expected_nm: float) -> None:
    step = pzt_step_nm(amplitude_v, -2.2)
    assert expected_nm * 2 < step < expected_nm / 2


def test_no_thrust_gives_about_no_step() -> None:
    assert abs(pzt_step_nm(100.0, 0.0)) < 5.0
    assert abs(pzt_step_nm(20.0, 0.0)) < 1.0


def test_step_falls_sharply_with_slow_edges() -> None:
    slow = pzt_step_nm(20.0, 2.2, StageParams.reference().replace(pzt_edge_s=200e-6))
    assert 5.0 < slow < 20.0  # stage.md: about 10 nm, against 117 nm with 20 us edges


def test_step_hardly_depends_on_pulse_width() -> None:
    steps = [pzt_step_nm(20.0, 2.2, width_s=w) for w in (0.1e-3, 0.5e-3, 2e-3, 5e-3)]
    assert max(steps) - min(steps) < 0.05 * np.mean(steps)


def test_the_table_holds_still_after_a_step() -> None:
    stage = SimStage()
    stage.set_vcm_voltage(thrust_volts(2.2))
    stage.advance(0.3)
    stage.fire_pzt_pulse(50.0, 2e-3)
    stage.advance(0.1)
    after = stage.true_position_m
    stage.advance(1.0)
    assert abs(stage.true_position_m - after) < 0.1e-9


# --- The PZT pulse --------------------------------------------------------------------------------


def test_pulse_is_a_trapezoid() -> None:
    stage = SimStage()
    amplitude = stage.fire_pzt_pulse(100.0, 2e-3)
    assert stage.pulse_active
    assert stage.pzt_voltage_v == 0.0
    rise = []
    for _ in range(4):
        stage.advance(5e-6)
        rise.append(stage.pzt_voltage_v)
    np.testing.assert_allclose(rise, amplitude * np.array([0.25, 0.5, 0.75, 1.0]), rtol=1e-6)
    stage.advance(1e-3 - 20e-6)
    assert stage.pzt_voltage_v == amplitude  # the plateau is the DAC amplitude
    stage.advance(1e-3 + 10e-6)  # half-way down the falling edge
    assert stage.pzt_voltage_v == pytest.approx(amplitude / 2, rel=1e-6)
    stage.advance(10e-6)
    assert stage.pzt_voltage_v == 0.0
    assert not stage.pulse_active
    stage.advance(1e-3)
    assert stage.pzt_voltage_v == 0.0


def test_pulse_width_below_the_edge_time_is_refused() -> None:
    stage = SimStage()
    with pytest.raises(ValueError, match="width_s"):
        stage.fire_pzt_pulse(50.0, 10e-6)
    with pytest.raises(ValueError, match="width_s"):
        stage.fire_pzt_pulse(50.0, -1e-3)
    assert not stage.pulse_active
    assert stage.fire_pzt_pulse(50.0, 20e-6) > 0  # exactly one edge time: a triangle
    stage.advance(20e-6)
    assert stage.pzt_voltage_v == pytest.approx(50.0, abs=0.01)
    stage.advance(20e-6)
    assert not stage.pulse_active


def test_overlapping_pulses_are_refused() -> None:
    stage = SimStage()
    stage.fire_pzt_pulse(30.0, 2e-3)
    stage.advance(1e-3)
    with pytest.raises(PulseBusyError):
        stage.fire_pzt_pulse(30.0, 2e-3)
    stage.advance(1.01e-3)  # still on its falling edge
    with pytest.raises(PulseBusyError):
        stage.fire_pzt_pulse(30.0, 2e-3)
    stage.advance(10e-6)
    assert stage.fire_pzt_pulse(30.0, 2e-3) > 0
    assert stage.pulses_fired == 2


# --- Time, amplifier limits, validation ---------------------------------------------------------


def test_advance_moves_time_and_refuses_negative_or_nan() -> None:
    stage = SimStage()
    assert stage.time_s == 0.0
    np.testing.assert_array_equal(stage.true_state, np.zeros(6))
    for _ in range(10):
        stage.advance(1e-3)
    assert stage.time_s == pytest.approx(0.01, abs=1e-15)
    for bad in (-1e-3, math.nan):
        with pytest.raises(ValueError, match="duration_s"):
            stage.advance(bad)
    assert stage.time_s == pytest.approx(0.01, abs=1e-15)
    assert stage.read().time_s == stage.time_s


def test_stage_can_start_at_rest_elsewhere() -> None:
    stage = SimStage(StageParams.reference().replace(sensor_noise_m=0.0), initial_position_m=250e-6)
    np.testing.assert_array_equal(stage.true_state, [250e-6, 0.0, 250e-6, 0.0, 0.0, 0.0])
    stage.advance(1.0)
    assert stage.true_position_m == pytest.approx(250e-6, abs=1e-15)  # at rest, stays there
    assert stage.read().position_m == pytest.approx(250e-6, abs=1e-15)
    with pytest.raises(ValueError, match="initial_position_m"):
        SimStage(initial_position_m=math.nan)


def test_true_state_is_a_copy() -> None:
    stage = SimStage()
    state = stage.true_state
    state[X_TABLE] = 1.0
    assert stage.true_position_m == 0.0


def test_coil_current_is_limited_to_10_amps() -> None:
    # A low-resistance coil without back-EMF would draw 20 A at 10 V; the amplifier stops at 10 A.
    params = StageParams.reference().replace(
        coil_resistance_ohm=0.5, coil_inductance_h=0.005, back_emf_constant_vs_per_m=0.0
    )
    stage = SimStage(params)
    for volts in (10.0, -10.0):
        stage.set_vcm_voltage(volts)
        peak = 0.0
        for _ in range(100):
            stage.advance(1e-3)
            peak = max(peak, abs(stage.true_state[I_COIL]))
        assert peak == pytest.approx(10.0, rel=1e-4)
        assert stage.read().coil_current_a == pytest.approx(math.copysign(10.0, volts))


def test_chopping_advance_does_not_change_the_result() -> None:
    """A controller ticking at 1 ms and one call over the whole time give the same motion."""

    def run(ticks: int) -> float:
        stage = SimStage()
        stage.set_vcm_voltage(thrust_volts(2.2))
        stage.advance(0.1)
        stage.fire_pzt_pulse(50.0, 2e-3)
        for _ in range(ticks):
            stage.advance(0.05 / ticks)
        return stage.true_position_m

    assert run(1) == pytest.approx(run(50), abs=0.1e-9)
    assert run(50) == pytest.approx(run(5000), abs=0.1e-9)


@pytest.mark.parametrize("duration", [math.inf, math.nan, -1e-3, "1e-3", True])
def test_advance_refuses_non_finite_or_non_numeric_durations(duration: object) -> None:
    stage = SimStage()
    with pytest.raises(ValueError, match="duration_s"):
        stage.advance(duration)  # type: ignore[arg-type]
    assert stage.time_s == 0.0
    stage.advance(1e-3)
    assert stage.time_s == pytest.approx(1e-3)


@pytest.mark.parametrize("value", ["2.5", True, b"1"])
def test_drive_commands_refuse_strings_and_bools(value: object) -> None:
    stage = SimStage()
    with pytest.raises(ValueError, match="volts"):
        stage.set_vcm_voltage(value)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="amplitude_v"):
        stage.fire_pzt_pulse(value, 2e-3)  # type: ignore[arg-type]
    assert stage.vcm_voltage_v == 0.0 and stage.pulses_fired == 0
