"""Tuning from the identified model: the gains a stage gets are searched on a plant built from
what was measured, kept only where they settle moves faster, bounded, and carried by the profile
into the controller; names that are not tunable are refused naming them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from backend.control.model import NominalModel
from backend.control.stage_profile import (
    ProfileError,
    StageProfile,
    load_profile,
    model_from_profile,
)
from backend.control.switching import SwitchingController, with_gains
from backend.control.tunings import SWITCHING_TUNINGS
from backend.runtime import tune

WEAK_MOTOR = dataclasses.replace(
    NominalModel.reference(), force_constant_n_per_a=3.0, back_emf_vs_per_m=3.0, resistance_ohm=5.5
)


def test_tuning_a_weak_motors_model_settles_its_batch_faster_within_bounds() -> None:
    plant = tune.plant_from_model(WEAK_MOTOR)
    assert plant.force_constant_n_per_a == 3.0 and plant.coil_resistance_ohm == 5.5
    result = tune.tune(WEAK_MOTOR, plant, seed=11, workers=2)
    before, after = result["before"], result["after"]
    assert result["gains"], result
    assert after["settled"] >= before["settled"] == tune.MOVES
    assert after["median_s"] < before["median_s"] * (1 - tune.MIN_GAIN), result
    for name, value in result["gains"].items():
        lo, hi = tune.BOUNDS.get(name, (0.0, float("inf")))
        assert lo <= value <= hi
    # The batch's figure is what the gains really give on that plant.
    tuned = dataclasses.replace(WEAK_MOTOR, gains=tuple(sorted(result["gains"].items())))
    assert tune.score(tuned, plant, 11) == (after["settled"], after["median_s"])


def test_gains_go_from_the_profile_into_the_controller(tmp_path: Path) -> None:
    profile = StageProfile(
        created="2026-12-18T20:00:00+00:00",
        stage="test",
        controller="hybrid",
        stage_time_s=40.0,
        gains={"rough.pole_rad_s": 112.0, "ifc.hold_thrust_fraction": 0.7},
    )
    path = tmp_path / "p.toml"
    profile.save(path)
    loaded = load_profile(path)
    assert loaded.gains == profile.gains
    controller = SwitchingController(SWITCHING_TUNINGS["hybrid"], model_from_profile(loaded))
    assert controller.tuning.rough.pole_rad_s == 112.0
    assert controller.tuning.ifc.hold_thrust_fraction == 0.7
    assert (
        controller.tuning.rough.max_accel_m_s2 == SWITCHING_TUNINGS["hybrid"].rough.max_accel_m_s2
    )
    # Rolled back ("nominal"): the gains are not used either.
    nominal = model_from_profile(dataclasses.replace(loaded, model="nominal"))
    assert nominal.gains == ()


def test_a_gain_that_is_not_tunable_is_refused_naming_it(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"gain 'rough\.profile' is not tunable"):
        with_gains(SWITCHING_TUNINGS["hybrid"], (("rough.profile", 1.0),))
    path = tmp_path / "p.toml"
    path.write_text('version = 1\n[gains]\n"rough.max_speed_m_s" = -1.0\n')
    with pytest.raises(ProfileError, match=r"gains.rough.max_speed_m_s must be a number > 0"):
        load_profile(path)
    path.write_text('version = 1\n[gains]\n"rough.profile" = 2.0\n')
    with pytest.raises(ProfileError, match=r"gains.rough.profile: not a tunable parameter"):
        load_profile(path)
