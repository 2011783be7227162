"""The time-optimal bound of `bench limit`: exact where a closed form exists, never beaten by the
controller, and moved by the stage's figures the way physics says."""

from __future__ import annotations

import dataclasses
import math

import pytest

from backend.control.model import NominalModel
from backend.hardware.sim_stage import Plant
from backend.hardware.stage import TICK_S
from backend.scenario.limit import RoughBound, breakaway_s, pulse_figures, run_limit


def test_a_bang_bang_move_without_coil_dynamics_takes_the_closed_form_time() -> None:
    """A coil without inductance, friction equal both ways, no damping, no back-EMF: a double
    integrator whose least time over d is accelerating at (F - f)/M then braking at (F + f)/M.
    On the 1 ms grid the LP needs at least that, and at most two ticks more."""
    ref = NominalModel.reference()
    model = dataclasses.replace(
        ref,
        inductance_h=1e-7,
        damping_ns_per_m=0.0,
        back_emf_vs_per_m=0.0,
        static_friction_n=ref.coulomb_friction_n,
    )
    thrust = model.force_constant_n_per_a * model.vcm_voltage_limit_v / model.resistance_ohm
    f, mass = model.coulomb_friction_n, model.total_mass_kg
    up, down = (thrust - f) / mass, (thrust + f) / mass
    bound = RoughBound(model, current_limit_a=100.0)
    for d in (20e-6, 100e-6, 450e-6):
        v_peak = math.sqrt(2.0 * d / (1.0 / up + 1.0 / down))
        exact = v_peak / up + v_peak / down
        ticks = bound.ticks(d, 1e-9, 1e-9)
        assert exact <= ticks * TICK_S <= exact + 2 * TICK_S, (d, exact, ticks)


def test_the_bound_grows_with_distance_mass_and_a_weaker_coil() -> None:
    ref = NominalModel.reference()
    base = RoughBound(ref, 10.0)
    heavy = RoughBound(dataclasses.replace(ref, total_mass_kg=2 * ref.total_mass_kg), 10.0)
    weak = RoughBound(dataclasses.replace(ref, resistance_ohm=2 * ref.resistance_ohm), 10.0)
    reach = 2e-6
    near, far = base.ticks(50e-6, reach, reach), base.ticks(450e-6, reach, reach)
    assert near < far
    assert heavy.ticks(450e-6, reach, reach) > far
    assert weak.ticks(450e-6, reach, reach) > far
    # Within a pulse's reach no rough move is needed; the breakaway costs its coil time.
    assert base.ticks(1.5e-6, reach, reach) == 0
    assert breakaway_s(ref, 0.0) > breakaway_s(ref, 0.5) > 0.0
    assert breakaway_s(ref, 1.0) == 0.0  # already past the static friction's current
    assert math.isinf(breakaway_s(dataclasses.replace(ref, resistance_ohm=20.0), 0.0))


def test_the_pzt_reach_is_the_largest_pulses_step_on_the_stage() -> None:
    """The full-amplitude step each way as the stage's feasibility figures put it (about
    1.9 um at 100 V, forward under a 2.2 N thrust; backward somewhat more), and a softer stack
    steps less."""
    plant = Plant.reference()
    pulses = pulse_figures(plant, 0.78 * plant.coulomb_friction_n, 1e-3)
    assert 1.9e-6 < pulses[1].step_m < 4e-6
    assert pulses[-1].step_m > pulses[1].step_m
    assert 0.0 < pulses[1].settle_s <= 0.02
    soft = pulse_figures(plant.replace(pzt_stroke_m_per_v=0.5e-7), 1.95, 1e-3)
    assert soft[1].step_m < 0.6 * pulses[1].step_m


@pytest.mark.parametrize("plant_kind", ["reference", "heavy, weak coil"])
def test_no_controller_move_beats_its_bound(plant_kind: str) -> None:
    """A lower bound the controller beats would be wrong: every move of the paper scenario and
    of seeded random moves settles no sooner than its bound, on the reference stage and on a
    heavier one with a weaker coil."""
    plant = Plant.reference()
    if plant_kind != "reference":
        plant = plant.replace(
            table_mass_kg=1.3, force_constant_n_per_a=3.4, back_emf_constant_vs_per_m=3.4
        )
    r = run_limit(plant, random_count=12, seed=3)
    moves = r["paper"] + r["random"]["each"]
    assert all(m["bound_s"] > 0.01 for m in moves)
    settled = [m for m in moves if m["settle_s"] is not None]
    assert len(settled) >= len(moves) // 2
    for m in settled:
        assert m["settle_s"] >= m["bound_s"], m
    assert r["paper"][0]["bound_s"] == pytest.approx(
        r["paper"][0]["rough_s"] + r["paper"][0]["precision_s"]
    )
