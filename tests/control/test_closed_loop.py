"""Closed loops on the simulated reference stage (sensor noise on, fixed seeds), run the way
`piezo-console scenario` runs them (backend.scenario.runner.run_moves), judged with the metrics
of spec/metrics.md: settled = the reading within 10 nm from settle_s to the end of the window."""

from __future__ import annotations

import numpy as np
import pytest

from backend.control.tunings import HYBRID
from backend.records import Mode
from backend.runtime.metrics import MoveMetrics
from backend.scenario.runner import RunResult, paper_targets, random_targets, run_moves
from sim import StageParams

ROUGH = Mode.ROUGH.code
HOLDING = Mode.HOLDING.code
PAPER_FORWARD_S, PAPER_BACKWARD_S = 1.28, 1.43  # the paper's measured totals


def window_modes(result: RunResult, j: int, ticks_per_window: int) -> np.ndarray:
    return result.telemetry.columns["mode"][j * ticks_per_window : (j + 1) * ticks_per_window]


def assert_settled_within_10_nm(m: MoveMetrics) -> None:
    assert m.settled, m
    assert abs(m.final_error_nm) <= 10.0 + 1e-6, m


@pytest.fixture(scope="module")
def paper_hybrid() -> RunResult:
    return run_moves("hybrid", *paper_targets(), seed=0)


@pytest.fixture(scope="module")
def paper_paper() -> RunResult:
    return run_moves("paper", *paper_targets(), seed=0)


# --- The paper scenario ---------------------------------------------------------------------


def test_paper_scenario_hybrid_settles_both_moves_within_10_nm(paper_hybrid: RunResult) -> None:
    forward, backward = paper_hybrid.moves
    assert (forward.target_um, backward.target_um) == (450.0, 200.0)
    for m in (forward, backward):
        assert_settled_within_10_nm(m)
        assert m.settle_s is not None and m.settle_s <= 0.35  # guard; 0.30 s is the benchmark's
        assert abs(m.true_final_error_nm) <= 10.0


def test_paper_scenario_paper_tuning_is_within_30_percent_of_the_papers_times(
    paper_paper: RunResult,
) -> None:
    forward, backward = paper_paper.moves
    for m, paper_s in ((forward, PAPER_FORWARD_S), (backward, PAPER_BACKWARD_S)):
        assert_settled_within_10_nm(m)
        assert m.settle_s is not None
        assert abs(m.settle_s - paper_s) <= 0.3 * paper_s
        # and its rough phase is the paper's 0.95 s within 30 % (precision does the rest)
        assert m.rough_s is not None and abs(m.rough_s - 0.95) <= 0.3 * 0.95
        assert m.pulses >= 3  # the last micrometres are done with the PZT


def test_the_hybrid_tuning_is_much_faster_than_the_papers(
    paper_hybrid: RunResult, paper_paper: RunResult
) -> None:
    for fast, slow in zip(paper_hybrid.moves, paper_paper.moves, strict=True):
        assert fast.settle_s is not None and slow.settle_s is not None
        assert fast.settle_s < 0.3 * slow.settle_s


# --- Backward moves, small moves, overshoot, holding ----------------------------------------


@pytest.mark.parametrize(("controller", "window_s"), [("hybrid", 1.5), ("paper", 2.5)])
def test_backward_moves_of_several_distances_settle_within_10_nm(
    controller: str, window_s: float
) -> None:
    """From 480 um down in steps of 10, 50, 120, 200, 70 and 1 um."""
    targets = [470e-6, 420e-6, 300e-6, 100e-6, 30e-6, 29e-6]
    result = run_moves(controller, targets, window_s, start_m=480e-6, seed=3)
    for m in result.moves:
        assert m.target_um < m.start_um
        assert_settled_within_10_nm(m)
        assert abs(m.true_final_error_nm) <= 10.0


SMALL_STEPS_M = [10e-9, 100e-9, 1e-6, 5e-6]


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["forward", "backward"])
def test_small_moves_from_holding_settle_within_10_nm_without_rough(sign: float) -> None:
    """First 300 um from rest, held; then 10 nm, 100 nm, 1 um, 5 um further, each from the
    holding state. Under eps (4 um for hybrid) the mode never goes to rough, and the table
    really moves: its true position ends within 5 nm of each new target (10 nm is one count)."""
    window_s, n = 1.0, 1000
    targets = [300e-6]
    for step in SMALL_STEPS_M:
        targets.append(targets[-1] + sign * step)
    result = run_moves("hybrid", targets, window_s, start_m=250e-6, seed=5)
    eps = HYBRID.switch_error_m
    assert eps == 4e-6
    for j, (m, step) in enumerate(zip(result.moves[1:], SMALL_STEPS_M, strict=True), start=1):
        assert window_modes(result, j - 1, n)[-1] == HOLDING  # it started in position
        assert_settled_within_10_nm(m)
        assert m.settle_s is not None and m.settle_s <= 0.35
        assert abs(m.true_final_error_nm) <= 5.0, m
        if step < eps:
            assert ROUGH not in window_modes(result, j, n), m
            assert abs(m.start_um - m.target_um) == pytest.approx(step * 1e6, abs=0.01)


def test_an_overshooting_pulse_is_taken_back() -> None:
    """A plant whose PZT steps twice what the nominal model expects (stroke x2): the first
    pulse of a small move overshoots by more than 1 um; the trim (or a reversed approach) takes
    it back and every move still settles within 10 nm, without going rough."""
    ref = StageParams.reference()
    plant = ref.replace(pzt_stroke_m_per_v=2 * ref.pzt_stroke_m_per_v)
    targets = [300e-6, 302e-6, 305.5e-6, 303e-6, 300e-6, 302.5e-6, 299e-6]
    result = run_moves("hybrid", targets, 1.0, params=plant, start_m=250e-6, seed=2)
    small = result.moves[1:]
    assert max(m.overshoot_um for m in small) > 1.0
    for j, m in enumerate(small, start=1):
        assert_settled_within_10_nm(m)
        assert ROUGH not in window_modes(result, j, 1000)


def test_overshoot_on_the_reference_plant_is_taken_back(paper_hybrid: RunResult) -> None:
    """The paper's forward move overshoots 450 um by about 2 um (past it, in the direction of
    travel) and still ends within 10 nm."""
    forward = paper_hybrid.moves[0]
    assert forward.overshoot_um > 0.5
    assert_settled_within_10_nm(forward)


def test_holding_keeps_the_reading_within_10_nm_for_2_s() -> None:
    """After settling, 2 s of holding: every reading within one count of the target, the true
    position within 15 nm (one count plus noise), and no PZT pulse needed."""
    targets = [450e-6, 123.456e-6, 200.005e-6]  # the last two off the sensor grid
    window_s, n = 2.6, 2600
    result = run_moves("hybrid", targets, window_s, seed=4)
    c = result.telemetry.columns
    for j, m in enumerate(result.moves):
        assert m.settle_s is not None and m.settle_s <= 0.35
        first = j * n + round(m.settle_s * 1000)
        held = slice(first, first + 2000)
        assert first + 2000 <= (j + 1) * n
        assert np.abs(c["position_um"][held] - m.target_um).max() <= 0.010 + 1e-9
        assert np.abs(c["true_position_um"][held] - m.target_um).max() <= 0.015
        assert np.mean(c["mode"][held] == HOLDING) > 0.75  # brief returns to precision: trims
        assert c["pzt_voltage_v"][held].max() == 0.0


def test_moves_to_the_soft_limits_stay_within_the_sensor_range() -> None:
    """Long moves to both soft limits (5 um inside the sensor ends) never leave the sensor's
    range, and settle within 10 nm."""
    result = run_moves("hybrid", [485e-6, -5e-6], 1.5, seed=0)
    for m in result.moves:
        assert_settled_within_10_nm(m)
    true_um = result.telemetry.columns["true_position_um"]
    assert true_um.max() <= 490.0
    assert true_um.min() >= -10.0


# --- The VCM-only baseline ------------------------------------------------------------------


def test_pid_baseline_ends_within_a_few_um_but_not_within_10_nm() -> None:
    """What the PZT buys: the VCM alone sticks short or hunts by tens of nm to a few um."""
    result = run_moves("pid", random_targets(10, 7), 1.5, start_m=250e-6, seed=7)
    errors_nm = np.array([abs(m.final_error_nm) for m in result.moves])
    assert sum(m.settled for m in result.moves) <= 2
    assert np.mean(errors_nm > 10.0) >= 0.8
    assert errors_nm.max() <= 5000.0
    assert np.median(errors_nm) <= 2000.0


def test_pid_baseline_on_the_paper_scenario(paper_hybrid: RunResult) -> None:
    pid = run_moves("pid", *paper_targets(), seed=0)
    for m in pid.moves:
        assert not m.settled
        assert abs(m.final_error_nm) <= 5000.0
    for m in paper_hybrid.moves:
        assert m.settled
