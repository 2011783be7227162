"""The compiled integrator against scipy's Radau on sim.derivatives with identical inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim import SimStage, SimulatorStalled, StageParams
from sim.benchmark import Command, pulse_case, run_reference, run_stage, stick_slip_move
from sim.integrator import (
    DEFAULT_ATOL,
    DEFAULT_RTOL,
    integrate,
    linear_propagators,
    new_work,
    pzt_voltage,
)

X_TABLE = 2


def radau(params: StageParams, commands: list[Command], ticks: int) -> np.ndarray:
    """The reference: Radau at rtol 1e-9. Against rtol 1e-10 (the benchmark's) its table
    position differs by 2e-15 m on the 100 V pulse and 1.8e-13 m at the end of the 440 um
    stick-slip move, thousands of times under the 1 nm judged, at a quarter of the cost on the
    move (12.6 s, not 55 s, on this 2-core machine)."""
    state, _, _ = run_reference(params, commands, ticks, "Radau", 1e-9, 1e-13)
    return state


@pytest.mark.slow
@pytest.mark.parametrize("amplitude_v", [10.0, 30.0, 100.0])
def test_pulse_under_forward_thrust_matches_radau_within_1_nm(amplitude_v: float) -> None:
    params = StageParams.reference()
    commands, ticks = pulse_case(amplitude_v)
    ours, _ = run_stage(params, commands, ticks)
    ref = radau(params, commands, ticks)
    assert abs(ours[X_TABLE] - ref[X_TABLE]) < 1e-9
    np.testing.assert_allclose(ours[[1, 3]], ref[[1, 3]], atol=1e-6)  # velocities, m/s
    # the case really moved the table: a 2.2 N presliding deflection plus the PZT step
    assert ref[X_TABLE] > 1.2e-6


@pytest.mark.slow
def test_open_loop_stick_slip_move_matches_radau_within_1_nm() -> None:
    params = StageParams.reference()
    commands, ticks = stick_slip_move(0, 5, 4.0), 500
    ours, _ = run_stage(params, commands, ticks)
    ref = radau(params, commands, ticks)
    assert 400e-6 < ref[X_TABLE] < 500e-6  # five bursts carry the table about 440 um
    assert abs(ours[X_TABLE] - ref[X_TABLE]) < 1e-9


@pytest.mark.slow
def test_lugre_pulse_matches_radau_and_differs_from_elasto_plastic() -> None:
    lugre = StageParams.reference().replace(friction_model="lugre")
    commands, ticks = pulse_case(30.0)
    ours, _ = run_stage(lugre, commands, ticks)
    ref = radau(lugre, commands, ticks)
    assert abs(ours[X_TABLE] - ref[X_TABLE]) < 1e-9
    elasto, _ = run_stage(StageParams.reference(), commands, ticks)
    assert abs(ours[X_TABLE] - elasto[X_TABLE]) > 1e-6  # LuGre creeps micrometres further


def test_exact_linear_steps_agree_with_pure_dormand_prince() -> None:
    """SimStage's linear-plus-adaptive stepping and the adaptive stepper alone, on one pulse."""
    params = StageParams.reference()
    commands, ticks = pulse_case(50.0)
    ours, _ = run_stage(params, commands, ticks)

    x = np.zeros(6)
    work, scratch = new_work()
    hold = SimStage(params).set_vcm_voltage(commands[0].volts)
    empty = np.zeros(4)
    integrate(
        x,
        0.0,
        0.05,
        hold,
        empty,
        empty,
        0,
        params.vector,
        DEFAULT_ATOL,
        DEFAULT_RTOL,
        work,
        scratch,
    )
    amp = SimStage(params).fire_pzt_pulse(50.0, 2e-3)
    knots_t = np.array([0.05, 0.05 + 20e-6, 0.052, 0.052 + 20e-6])
    knots_v = np.array([0.0, amp, amp, 0.0])
    integrate(
        x,
        0.05,
        0.1,
        hold,
        knots_t,
        knots_v,
        4,
        params.vector,
        DEFAULT_ATOL,
        DEFAULT_RTOL,
        work,
        scratch,
    )
    assert abs(x[X_TABLE] - ours[X_TABLE]) < 0.2e-9
    assert x[X_TABLE] - 1.2e-6 > 300e-9  # the pulse stepped the table


def test_a_hold_runs_on_exact_linear_steps() -> None:
    """While the friction stays elastic the stage takes the exact 1 ms matrix-exponential steps."""
    stage = SimStage()
    stage.set_vcm_voltage(2.0)
    stage.advance(1.0)
    stats = stage.integrator_stats
    assert stats["linear_steps"] >= 1000
    assert stats["linear_steps"] <= 1100
    assert stats["steps"] == 0  # no adaptive step needed


def test_linear_propagator_is_the_matrix_exponential() -> None:
    """One 1 ms step of the presliding model from a displaced state, against eigen-decomposition."""
    params = StageParams.reference()
    phi, gamma, ab = linear_propagators(params)
    a, b = ab[:, :6], ab[:, 6:]
    h = 1e-3
    w, v = np.linalg.eig(a)
    v_inv = np.linalg.inv(v)
    expected = (v @ np.diag(np.exp(w * h)) @ v_inv).real
    np.testing.assert_allclose(phi[6], expected, rtol=1e-6, atol=1e-9)
    # zero-order hold: Gamma = int_0^h exp(A s) ds B; A has a zero eigenvalue (X - z is constant
    # while elastic), whose integral is h
    small = np.abs(w) < 1e-9
    integral = np.where(small, h, (np.exp(w * h) - 1.0) / np.where(small, 1.0, w))
    np.testing.assert_allclose(
        gamma[6], (v @ np.diag(integral) @ v_inv @ b).real, rtol=1e-6, atol=1e-12
    )


def test_pzt_waveform_is_piecewise_linear_through_the_knots() -> None:
    knots_t = np.array([1.0, 1.5, 3.0, 3.5])
    knots_v = np.array([0.0, 100.0, 100.0, 0.0])
    samples = [pzt_voltage(t, knots_t, knots_v, 4) for t in (0.5, 1.0, 1.25, 2.0, 3.25, 3.5, 9.0)]
    np.testing.assert_allclose(samples, [0.0, 0.0, 50.0, 100.0, 50.0, 0.0, 0.0])
    assert pzt_voltage(2.0, knots_t, knots_v, 0) == 0.0


# The state in which `scenario random --controller paper --count 22 --seed 1` hung for ever: a
# pulse's falling-edge corner 7e-15 s after the start of a 1 ms advance at t = 32.772 s, closer
# than the integrator's time tolerance there (3e-14 s) yet farther than the 1e-15 s its corner
# search used, so neither loop moved time on.
HANG_REPLAY = {
    "time_s": 32.77200000001432,
    "duration_s": 1e-3,
    "state": [
        0.00013916116509584138,
        -0.022503435559037374,
        0.0001563988304313768,
        0.0016570901095096136,
        -1.0234620000351451e-06,
        -0.25097919029330307,
    ],
    "vcm_voltage_v": -0.86395263671875,
    "knots_t": [32.77000000001433, 32.77002000001433, 32.77200000001433, 32.77202000001433],
    "knots_v": [0.0, 149.99771118164062, 149.99771118164062, 0.0],
    "n_knots": 4,
    "work": [7.259001296526213e-06, 0.047829118883552735, 0.0, 0.0, 0.0, -1.0],
    "params": StageParams.reference().as_dict(),
    "physics_vector": StageParams.reference().vector.tolist(),
    "atol": DEFAULT_ATOL.tolist(),
    "rtol": DEFAULT_RTOL,
}


def test_a_pulse_corner_within_rounding_of_a_tick_does_not_hang_the_integrator() -> None:
    stage = SimStage.from_replay(HANG_REPLAY)
    stage.advance(1e-3)
    assert stage.time_s == pytest.approx(32.77300000001432, abs=1e-12)
    assert stage.integrator_stats["steps"] < 500
    assert not stage.pulse_active or stage.pzt_voltage_v < 150.0


def test_paper_controller_random_moves_run_past_the_move_that_hung() -> None:
    from backend.scenario.runner import random_targets, run_moves

    result = run_moves("paper", random_targets(24, 1), 1.5, seed=1, start_m=250e-6)
    assert len(result.moves) == 24
    assert result.sim_time_s == pytest.approx(36.0)


def test_a_spent_step_budget_is_a_named_fault_with_a_replayable_state() -> None:
    stage = SimStage()
    stage.set_vcm_voltage(3.0)
    stage.advance(0.01)
    stage.fire_pzt_pulse(100.0, 1e-3)
    stage.step_budget_per_s = 0.0  # only the floor: far too few steps for 1 s with a pulse
    with pytest.raises(SimulatorStalled, match="step budget") as caught:
        stage.advance(1.0)
    replay = caught.value.replay
    assert replay["time_s"] == pytest.approx(0.01)
    assert 0.01 < stage.time_s < 1.01  # left where the integrator got to, not at the end
    again = SimStage.from_replay(json.loads(json.dumps(replay)))  # survives a JSON file
    again.advance(replay["duration_s"])
    reference = SimStage()
    reference.set_vcm_voltage(3.0)
    reference.advance(0.01)
    reference.fire_pzt_pulse(100.0, 1e-3)
    reference.advance(1.0)
    assert again.time_s == pytest.approx(1.01)
    assert again.true_position_m == pytest.approx(reference.true_position_m, abs=1e-12)


def test_cutting_a_pulse_slews_the_pzt_down_from_where_it_is() -> None:
    stage = SimStage()
    stage.fire_pzt_pulse(100.0, 2e-3)
    stage.advance(1e-3)
    assert stage.pzt_voltage_v == pytest.approx(100.0, rel=1e-3)
    stage.cut_pzt_pulse()
    stage.advance(10e-6)
    assert 40.0 < stage.pzt_voltage_v < 60.0  # half way down a 20 us edge
    stage.advance(10e-6 + 1e-9)
    assert stage.pzt_voltage_v == 0.0
    assert not stage.pulse_active


def test_the_linear_steps_propagators_match_scipys_expm_and_keep_a_table_at_rest() -> None:
    """The integrator's own matrix exponential (no scipy.linalg in a control loop's process)
    against scipy.linalg.expm at every step level, on the reference and on a stiff stack."""
    import scipy.linalg

    from sim.integrator import LINEAR_BASE_STEP_S, LINEAR_LEVELS
    from sim.physics import presliding_model

    ref = StageParams.reference()
    for params in (ref, ref.replace(pzt_stiffness_n_per_m=ref.pzt_stiffness_n_per_m * 2)):
        a, b = presliding_model(params)
        aug = np.zeros((8, 8))
        aug[:6, :6], aug[:6, 6:] = a, b
        phi, gamma, _ = linear_propagators(params)
        for level in range(LINEAR_LEVELS):
            want = scipy.linalg.expm(aug * LINEAR_BASE_STEP_S * 2**level)[:6]
            got = np.hstack([phi[level], gamma[level]])
            assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max(), level
        at_rest = np.array([250e-6, 0.0, 250e-6, 0.0, 0.0, 0.0])  # shaft and table 250 um out
        assert np.abs(phi[-1] @ at_rest - at_rest).max() < 1e-17
