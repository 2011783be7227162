"""The supervisor's transition table (SwitchingController), on the simulated reference stage with
sensor noise: idle -> rough -> precision -> holding, and back when disturbed."""

from __future__ import annotations

import numpy as np
import pytest

from backend.control.switching import SwitchingTuning
from backend.control.tunings import HYBRID, PAPER
from tests.control.harness import Loop

TOL_M = 10e-9 * (1 + 1e-6)  # one sensor count, compared without float noise
MOVES = [(0.0, 450e-6), (450e-6, 200e-6), (100e-6, 130e-6)]


def test_idle_until_commanded_then_rough_on_a_far_target() -> None:
    loop = Loop(HYBRID, start_m=100e-6)
    assert loop.ctrl.mode == "idle"
    loop.run(0.05)
    assert set(loop.record.mode) == {"idle"}
    assert loop.ctrl.vcm_voltage_v == 0.0
    assert abs(loop.stage.true_position_m - 100e-6) < 1e-12  # nothing pushed the table
    loop.command(100e-6 + 50e-6)
    assert loop.ctrl.mode == "rough"


@pytest.mark.parametrize("tuning", [HYBRID, PAPER], ids=lambda t: t.name)
@pytest.mark.parametrize(("start_m", "target_m"), MOVES)
def test_rough_hands_over_to_precision_only_near_the_target_and_slow(
    tuning: SwitchingTuning, start_m: float, target_m: float
) -> None:
    loop = Loop(tuning, start_m=start_m)
    loop.command(target_m)
    loop.run(2.0 if tuning is PAPER else 0.6)
    rec = loop.record
    modes = rec.mode
    switch = modes.index("precision")
    assert set(modes[:switch]) == {"rough"}
    eps = tuning.switch_error_m
    assert abs(target_m - rec.reading_m[switch]) < eps
    v_est = rec.array("velocity_estimate_m_s")
    if tuning.rough.profile == "triple-pole":
        # the paper's reference never ends: standstill is the only way in
        assert np.all(np.abs(v_est[switch + 1 - tuning.standstill_ticks : switch + 1]) < 20e-6)
    else:
        # or the quintic ended with the table slow (under 1 mm/s)
        assert abs(v_est[switch]) < 20 * tuning.standstill_m_per_s
    # the first PZT pulse (if the last micrometres need any) fires on a table at rest, not on
    # one that still slides from the rough move (later ones follow each other's slips)
    pulse_ticks = np.flatnonzero(rec.array("pulse_v") > 0.0)
    if pulse_ticks.size:
        assert pulse_ticks[0] > switch
        assert abs(rec.true_speed_m_s[pulse_ticks[0]]) < 10e-6
    # and it ends holding within 10 nm
    assert loop.ctrl.mode == "holding"
    assert abs(target_m - rec.reading_m[-1]) <= TOL_M


@pytest.mark.parametrize(("start_m", "target_m"), MOVES)
def test_precision_turns_to_holding_once_in_position(start_m: float, target_m: float) -> None:
    loop = Loop(HYBRID, start_m=start_m)
    loop.command(target_m)
    loop.run(1.0)
    rec = loop.record
    first_hold = rec.mode.index("holding")
    assert first_hold < 400  # ms
    reading = rec.array("reading_m")
    holding = np.array([m == "holding" for m in rec.mode])
    # while it says holding, the reading is within one count of the target
    assert np.all(np.abs(target_m - reading[holding]) <= TOL_M)
    assert holding[-300:].all()


@pytest.mark.parametrize("push_v", [6.0, -6.0, 2.0])
def test_a_small_push_while_holding_goes_back_to_precision_not_rough(push_v: float) -> None:
    """The VCM driven at push_v for 5 ms behind the controller's back: the table is knocked by
    tens of nm to 2 um (more than the lock tolerance, less than eps); the IFC takes it back."""
    loop = Loop(HYBRID, start_m=250e-6)
    loop.settle_into_holding(300e-6)
    k0 = loop.ticks
    loop.run(0.005, push_v=push_v)
    loop.run(0.8)
    rec = loop.record
    knocked = np.abs(rec.array("true_m")[k0:] - 300e-6).max()
    assert 30e-9 < knocked < HYBRID.switch_error_m
    modes = [m for _, m in rec.transitions(k0)]
    assert modes[:3] == ["holding", "precision", "holding"]
    assert "rough" not in modes
    assert loop.ctrl.mode == "holding"
    assert abs(300e-6 - rec.reading_m[-1]) <= TOL_M


@pytest.mark.parametrize("step_m", [2e-6, -3e-6, 0.2e-6])
def test_a_near_target_at_standstill_goes_straight_to_precision(step_m: float) -> None:
    loop = Loop(HYBRID, start_m=250e-6)
    loop.settle_into_holding(300e-6)
    k0 = loop.ticks
    loop.command(300e-6 + step_m)
    assert loop.ctrl.mode == "precision"
    loop.run(0.6)
    rec = loop.record
    assert "rough" not in rec.mode[k0:]
    assert loop.ctrl.mode == "holding"
    assert abs(300e-6 + step_m - rec.reading_m[-1]) <= TOL_M


def test_a_near_target_while_the_table_slides_goes_to_rough() -> None:
    """Standstill is part of the condition: a target 2 um ahead of a table sliding at mm/s is
    not a job for the PZT."""
    loop = Loop(HYBRID)
    loop.command(450e-6)
    while abs(loop.ctrl.velocity_m_per_s) < 2e-3:  # under way (about 60 ms in)
        loop.run(0.001)
        assert loop.ticks < 100
    here = loop.stage.read().position_m
    loop.command(here + 2e-6)
    assert loop.ctrl.mode == "rough"
    loop.run(0.6)
    assert loop.ctrl.mode == "holding"
    assert abs(here + 2e-6 - loop.record.reading_m[-1]) <= TOL_M


@pytest.mark.parametrize("push_v", [8.0, -10.0])
def test_a_far_disturbance_goes_back_to_rough(push_v: float) -> None:
    """The VCM driven at push_v behind the controller's back until the table has slid 12 um
    (about 10 ms): precision gives up once the error reaches 2 eps, the rough move brings it
    back, and it holds within 10 nm again."""
    loop = Loop(HYBRID, start_m=250e-6)
    loop.settle_into_holding(300e-6)
    k0 = loop.ticks
    while abs(loop.stage.true_position_m - 300e-6) < 12e-6:
        loop.run(0.001, push_v=push_v)
        assert loop.ticks - k0 < 40
    loop.run(1.0)
    rec = loop.record
    assert np.abs(rec.array("true_m")[k0:] - 300e-6).max() > 2 * HYBRID.switch_error_m
    changes = rec.transitions(k0)
    modes = [m for _, m in changes]
    assert "rough" in modes
    back_to_rough = next(k for k, m in changes if m == "rough")
    assert abs(300e-6 - rec.reading_m[back_to_rough]) >= 2 * HYBRID.switch_error_m
    assert modes[-1] == "holding"
    assert abs(300e-6 - rec.reading_m[-1]) <= TOL_M
