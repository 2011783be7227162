"""The impact force controller alone on the simulated reference stage (sensor noise on): from rest
a few micrometres short of the target, hold thrust on the VCM, PZT pulses sized by a step model
whose gain it learns from each pulse's measured step."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from backend.control.tunings import HYBRID, PAPER
from tests.control.harness import Pulse, run_ifc

START_M = 100e-6


def wanted_step_m(pulse: Pulse, threshold_v: float) -> float:
    """The step the law asked for: its model step = k (V - V0)^1.5 solved for V."""
    return pulse.gain_m * (pulse.amplitude_v - threshold_v) ** 1.5


def measured_step_m(pulse: Pulse) -> float:
    return pulse.direction * (pulse.after_m - pulse.before_m)


@pytest.mark.parametrize("distance_m", [2e-6, 3e-6, -3e-6, 0.6e-6])
def test_hybrid_ifc_locks_within_10_nm_in_a_few_pulses(distance_m: float) -> None:
    run = run_ifc(HYBRID, HYBRID.ifc, START_M, START_M + distance_m)
    assert run.locked_tick is not None
    assert run.locked_tick <= 300  # ms after entering the precision state
    assert len(run.pulses) <= 4
    if abs(distance_m) >= 2e-6:  # beyond what the hold thrust's elastic deflection covers
        assert len(run.pulses) >= 1
    assert abs(run.true_error_m) <= 10e-9
    assert abs(run.reading_error_m) <= 10e-9


@pytest.mark.parametrize("distance_m", [3e-6, -3e-6])
def test_step_gain_learns_the_measured_step(distance_m: float) -> None:
    """The paper's IFC (aims at 60 % of the remaining error, so it fires many pulses) started
    with a step gain 5.7x too high: its first pulse moves the table a seventh of what it wanted;
    within three pulses the steps match the wanted ones within 30 %, and it still locks within
    10 nm."""
    ifc = dataclasses.replace(PAPER.ifc, step_gain_m=1.2e-8)  # the tuning's is 2.1e-9
    run = run_ifc(PAPER, ifc, START_M, START_M + distance_m)
    ratios = [measured_step_m(p) / wanted_step_m(p, ifc.threshold_v) for p in run.pulses]
    assert len(ratios) >= 5
    assert ratios[0] < 0.3
    # the pulses in the middle of the approach (the last ones are a few sensor counts, where
    # 10 nm of quantization and the 16-sample lock average dominate)
    middle = ratios[3:-1]
    assert all(0.7 < r < 1.4 for r in middle)
    assert max(abs(math.log(r)) for r in middle) < 0.5 * abs(math.log(ratios[0]))
    # the gain itself came down from its wrong start (the measured one is 1.7e-9 to 2.5e-9)
    gains = [p.gain_m for p in run.pulses]
    assert gains[3] < 0.3 * gains[0]
    assert run.locked_tick is not None
    assert abs(run.true_error_m) <= 10e-9


def test_pulses_shrink_as_the_table_approaches() -> None:
    """Aiming at a fraction of the remaining error, one side: each pulse smaller than the last,
    no step past the target by more than the trim can take back (a few hundred nm)."""
    run = run_ifc(PAPER, PAPER.ifc, START_M, START_M + 3e-6)
    amplitudes = np.array([p.amplitude_v for p in run.pulses])
    assert amplitudes.size >= 4
    assert np.all(np.diff(amplitudes[:-1]) < 0)
    target = START_M + 3e-6
    assert max(p.after_m for p in run.pulses) - target < 0.1e-6
    assert abs(run.true_error_m) <= 10e-9


@pytest.mark.parametrize("distance_m", [3e-6, -3e-6])
def test_a_far_too_high_step_gain_is_driven_down_until_the_table_moves(distance_m: float) -> None:
    """Step gain 50x too high: the first pulses (11.5 V) barely move the table (under 30 nm,
    below what a step can be measured from); the law drives harder pulse by pulse and still
    locks within 10 nm in under 0.4 s and a dozen pulses."""
    ifc = dataclasses.replace(PAPER.ifc, step_gain_m=1e-7)
    run = run_ifc(PAPER, ifc, START_M, START_M + distance_m)
    amplitudes = [p.amplitude_v for p in run.pulses]
    assert measured_step_m(run.pulses[0]) < 30e-9
    assert amplitudes[3] > 2 * amplitudes[0]
    assert len(run.pulses) <= 12
    assert run.locked_tick is not None and run.locked_tick < 400
    assert abs(run.true_error_m) <= 10e-9
