"""Commissioning a simulated stage: the figures it measures are the plant's, the controller built
on them drives a stage the nominal model cannot, a profile survives its file, and a stop or a
jammed guide leaves the stage at rest with nothing changed."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from backend.control import commissioning as cm
from backend.control import fits
from backend.control.model import NominalModel
from backend.control.stage_profile import ProfileError, load_profile, model_from_profile
from backend.hardware.sim_stage import Plant, SimulatedStage
from backend.runtime import commands as cmd
from backend.runtime.commission import Commissioning, CommissioningStopped, LockstepBench
from backend.scenario.commission import (
    THRUST_MARGIN,
    commission_plant,
    drive_limit_thrust_n,
    family_plants,
    family_row,
    static_friction_n,
)
from backend.scenario.runner import random_targets, run_moves

REF = Plant.reference()
DOUBLE_FRICTION = REF.replace(coulomb_friction_n=5.0, static_friction_n=6.0)


@pytest.fixture(scope="module")
def reference_profile():  # type: ignore[no-untyped-def]
    return commission_plant(REF, seed=3)


def test_commissioning_measures_the_plant_it_drives(reference_profile) -> None:  # type: ignore[no-untyped-def]
    m = reference_profile.measured
    expected = {
        "total_mass_kg": (REF.shaft_mass_kg + REF.table_mass_kg, 0.02),
        "kinetic_friction_forward_n": (REF.coulomb_friction_n, 0.02),
        "kinetic_friction_backward_n": (REF.coulomb_friction_n, 0.02),
        "static_friction_forward_n": (REF.static_friction_n, 0.02),
        "static_friction_backward_n": (REF.static_friction_n, 0.02),
        "presliding_stiffness_forward_n_per_m": (REF.bristle_stiffness_n_per_m, 0.05),
        "coil_resistance_ohm": (REF.coil_resistance_ohm, 0.05),
        "coil_inductance_h": (REF.coil_inductance_h, 0.05),
        "force_constant_n_per_a": (REF.force_constant_n_per_a, 0.02),
    }
    for key, (true, rel) in expected.items():
        assert m[key].value == pytest.approx(true, rel=rel), key
        assert m[key].uncertainty > 0.0, f"{key} has no uncertainty"
    assert m["sensor_resolution_m"].value == pytest.approx(REF.sensor_resolution_m, rel=1e-6)
    assert reference_profile.stage_time_s <= 60.0


def test_a_profile_survives_its_file_and_bad_ones_are_refused_naming_the_key(
    reference_profile,
    tmp_path: Path,  # type: ignore[no-untyped-def]
) -> None:
    path = tmp_path / "stage.toml"
    reference_profile.save(path)
    again = load_profile(path)
    assert again.measured == reference_profile.measured
    assert again.model == reference_profile.model
    assert model_from_profile(again) == model_from_profile(reference_profile)
    text = path.read_text()
    for bad, named in (
        (text.replace("version = 1", "version = 7"), "version"),
        ("what = 1\n" + text, "what"),
        (
            text.replace(
                "[measured.total_mass_kg]\nvalue = ", "[measured.total_mass_kg]\nvalue = -"
            ),
            "total_mass_kg",
        ),
        ("version = 1\n[measured.table_colour]\nvalue = 1.0\n", "table_colour"),
    ):
        path.write_text(bad)
        with pytest.raises(ProfileError, match=named):
            load_profile(path)


def test_a_value_kept_nominal_is_marked_so_in_the_file_and_the_model_keeps_its_own(
    reference_profile,
    tmp_path: Path,  # type: ignore[no-untyped-def]
) -> None:
    why = "not measured in 3 pulse series: a poor fit"
    measured = dict(reference_profile.measured)
    measured["pzt_step_gain_forward_m"] = cm.Measured(
        3e-10, 0.0, "m/V^1.5", source="nominal", reason=why
    )
    profile = dataclasses.replace(reference_profile, measured=measured, model="commissioned")
    path = tmp_path / "stage.toml"
    profile.save(path)
    text = path.read_text()
    assert 'source = "nominal"' in text and why in text and 'source = "measured"' in text
    again = load_profile(path)
    assert again.measured["pzt_step_gain_forward_m"] == measured["pzt_step_gain_forward_m"]
    backward = reference_profile.measured["pzt_step_gain_backward_m"].value
    # Only the value measured goes into the model (the two directions' mean otherwise).
    assert model_from_profile(again).pzt_step_gain_m == backward
    path.write_text(text.replace('source = "nominal"', 'source = "guessed"'))
    with pytest.raises(ProfileError, match=r"pzt_step_gain_forward_m\.source"):
        load_profile(path)


def test_the_commissioned_model_drives_a_stage_with_twice_the_friction() -> None:
    profile = commission_plant(DOUBLE_FRICTION, seed=2)
    assert profile.model == "commissioned", profile.validation
    model = model_from_profile(profile)
    assert model.coulomb_friction_n == pytest.approx(5.0, rel=0.02)
    targets = random_targets(12, 4)
    nominal = run_moves("hybrid", targets, 1.2, params=DOUBLE_FRICTION, seed=4, start_m=250e-6)
    tuned = run_moves(
        "hybrid", targets, 1.2, params=DOUBLE_FRICTION, seed=4, start_m=250e-6, model=model
    )

    def within_1_s(moves: list) -> int:  # type: ignore[type-arg]
        return sum(m.settle_s is not None and m.settle_s <= 1.0 for m in moves)

    assert within_1_s(tuned.moves) == len(targets)
    assert within_1_s(nominal.moves) < len(targets) // 2


def test_a_stop_mid_commissioning_leaves_the_drives_at_zero() -> None:
    stage = SimulatedStage(REF, seed=0)
    config = cmd.ServoConfig.for_sensor(REF.sensor_min_m, REF.sensor_max_m)
    ticks = {"n": 0}

    def stop() -> str | None:
        ticks["n"] += 1
        return "operator pressed Stop" if ticks["n"] > 1500 else None  # in the breakaway ramps

    run = Commissioning.lockstep(stage, config, stop=stop)
    with pytest.raises(CommissioningStopped, match="operator pressed Stop"):
        run.measure()
    assert stage.vcm_voltage_v == 0.0 and stage.pzt_voltage_v == 0.0


def test_a_jammed_guide_stops_commissioning_naming_the_experiment() -> None:
    jammed = REF.replace(coulomb_friction_n=40.0, static_friction_n=48.0)
    stage = SimulatedStage(jammed, seed=0, initial_position_m=240e-6)
    config = cmd.ServoConfig.for_sensor(REF.sensor_min_m, REF.sensor_max_m)
    bench = LockstepBench(stage, config, NominalModel.reference())
    bench.run("rest", "rest")
    with pytest.raises(cm.CommissioningError, match="breakaway forward: the table did not move"):
        bench.run("breakaway", "breakaway", (1.0, 0.0))
    assert stage.vcm_voltage_v == 0.0


def test_a_family_of_stages_is_drawn_from_the_declared_ranges_and_skips_only_undrivable_ones() -> (
    None
):
    """`bench commission --family N --seed S`: N stages unlike the reference, the same for the
    same seed; every one within the declared ranges, and a draw skipped only when its coil cannot
    push 1.5 times its static friction at the drive limit."""
    family, skipped = family_plants(40, seed=1)
    again, _ = family_plants(40, seed=1)
    other, _ = family_plants(40, seed=2)
    assert len(family) == 40 and family == again and family != other
    assert skipped > 0  # the ranges do hold stages no coil of theirs can move
    for plant in family.values():
        row = family_row(plant)
        # the stage's own friction, as its table's weight makes it
        assert row["thrust_at_limit_n"] >= THRUST_MARGIN * static_friction_n(plant)
        assert 0.5 <= plant.table_mass_kg <= 2.0
        assert 2.5 <= plant.force_constant_n_per_a <= 5.0
        assert plant.back_emf_constant_vs_per_m == plant.force_constant_n_per_a
        assert 2.5 <= plant.coil_resistance_ohm <= 6.0 and 50 <= row["coil_inductance_mh"] <= 150
        assert 1.0 <= row["coulomb_friction_n"] <= 6.0
        assert 1.1 <= plant.static_friction_n / plant.coulomb_friction_n <= 1.3
        assert 0.3 <= row["pzt_stroke_x"] <= 2.0 and 0.2 <= row["pzt_stiffness_x"] <= 2.0
        assert 0.75 <= plant.breakaway_ratio <= 0.95 and 0 <= row["sensor_noise_nm"] <= 2.0
    weak = REF.replace(
        force_constant_n_per_a=2.5,
        back_emf_constant_vs_per_m=2.5,
        coil_resistance_ohm=6.0,
        coulomb_friction_n=3.5,
        static_friction_n=4.5,
    )
    assert drive_limit_thrust_n(weak) < THRUST_MARGIN * static_friction_n(weak)  # 4.2 < 6.75 N


# A shorter, softer PZT stack than the reference: its pulses step a few sensor counts, and the
# first series' fit of the step law was too uncertain (commissioning refused the stage, "a poor
# fit", though the nominal controller settles every move on it).
SHORT_SOFT_STACK = REF.replace(
    pzt_stroke_m_per_v=REF.pzt_stroke_m_per_v * 0.3,
    pzt_stiffness_n_per_m=REF.pzt_stiffness_n_per_m * 0.25,
)


def test_a_short_soft_stack_is_commissioned_with_more_pulse_series_each_shown() -> None:
    steps: list[str] = []
    profile = commission_plant(SHORT_SOFT_STACK, 0, progress=lambda step, _: steps.append(step))
    # Each repetition shown, and why: the first series' fit, too uncertain, then the second.
    assert any("pulses forward: " in s and "poor fit" in s and "150 V" in s for s in steps), steps
    assert "pulses forward, series 2" in steps, steps
    for name in ("forward", "backward"):
        gain = profile.measured[f"pzt_step_gain_{name}_m"]
        if gain.source == "measured":
            assert gain.uncertainty <= fits.MAX_RELATIVE_UNCERTAINTY[gain_key(name)] * gain.value
        else:
            assert gain.source == "nominal" and "pulse series" in gain.reason, gain
    # The file keeps each value's source, and the controller built on it drives the stage.
    model = model_from_profile(profile)
    ran = run_moves(
        "hybrid",
        random_targets(8, 3),
        1.0,
        params=SHORT_SOFT_STACK,
        seed=3,
        start_m=250e-6,
        model=model,
    )
    assert all(m.settled for m in ran.moves), [m.settle_s for m in ran.moves]


def gain_key(name: str) -> str:
    return f"pzt_step_gain_{name}_m"


# A heavier table than "table mass x1.7" on a weaker motor than "weak motor (3.0 N/A, 5.5
# ohm)": at its breakaway thrust it accelerates so slowly that the breakaway shots' slides gave
# too few windows of sliding ("4 windows of sliding, too few each way": commissioning refused
# it, and the nominal controller settles 1 of 12 moves on it).
HEAVY_ON_WEAK = REF.replace(
    table_mass_kg=REF.table_mass_kg * 1.9,
    force_constant_n_per_a=2.8,
    back_emf_constant_vs_per_m=2.8,
    coil_resistance_ohm=6.0,
)


def test_a_heavy_table_on_a_weak_motor_is_commissioned_with_slides_of_its_own() -> None:
    steps: list[str] = []
    profile = commission_plant(HEAVY_ON_WEAK, 0, progress=lambda step, _: steps.append(step))
    assert any(s.startswith("sliding: ") and "slides 1 forward and backward at" in s for s in steps)
    mass = profile.measured["total_mass_kg"]
    true_mass = HEAVY_ON_WEAK.table_mass_kg + HEAVY_ON_WEAK.shaft_mass_kg
    assert mass.source == "measured" and mass.value == pytest.approx(true_mass, rel=0.05), mass
    kinetic = profile.measured["kinetic_friction_forward_n"].value
    # friction grows with the table's weight: 3.5 N here for the reference's 2.5 N
    coulomb = HEAVY_ON_WEAK.coulomb_friction_n * HEAVY_ON_WEAK.friction_scale
    assert kinetic == pytest.approx(coulomb, rel=0.05)
    ran = run_moves(
        "hybrid",
        random_targets(8, 4),
        1.0,
        params=HEAVY_ON_WEAK,
        seed=4,
        start_m=250e-6,
        model=model_from_profile(profile),
    )
    assert all(m.settled for m in ran.moves), [m.settle_s for m in ran.moves]


def test_a_coil_weaker_than_the_static_friction_is_refused_with_both_figures() -> None:
    weak = REF.replace(
        force_constant_n_per_a=2.5,
        back_emf_constant_vs_per_m=2.5,
        coil_resistance_ohm=6.0,
        coulomb_friction_n=3.5,
        static_friction_n=4.5,
    )
    with pytest.raises(cm.CommissioningError) as refused:
        commission_plant(weak, 0)
    text = str(refused.value)
    # 10 V over 6 ohm: 1.67 A, 4.2 N at the force constant the VCM's bench measured
    assert "breakaway forward: the table did not move at the amplifier's limit (10 V" in text
    assert "1.67 A in the coil: about 4.1" in text and "at 2.5 N/A" in text, text
    assert "static friction is more than the coil can give" in text, text


def test_a_coil_of_little_friction_is_measured_with_its_steps_again() -> None:
    """Stage 13 of `bench commission --family 40 --seed 1`: 1.1 N of friction, so its coil steps
    (under half the breakaway current) move the current by a few monitor counts, and the fit of
    its inductance was "10 % uncertain, at most 10 % is used": commissioning refused it."""
    stage = family_plants(40, seed=1)[0]["stage 13"]
    steps: list[str] = []
    profile = commission_plant(stage, 0, progress=lambda step, _: steps.append(step))
    assert any(s.startswith("coil: coil_inductance_h") and "the steps again" in s for s in steps)
    inductance = profile.measured["coil_inductance_h"]
    assert inductance.value == pytest.approx(stage.coil_inductance_h, rel=0.1), inductance
    assert inductance.uncertainty <= 0.1 * inductance.value


def test_a_light_table_on_a_slow_coil_is_centred_by_braked_breakaway_shots() -> None:
    """Static friction 1.29 times kinetic, a 54 ms coil, 0.75 kg (family 40 seed 1, stage 22):
    released with its L/R alone, the first shot from 0 um slid to 367 um and the next one back
    ran into the soft limit, so commissioning stopped in centring. Braked, each shot slides
    well within the room a breakaway has, and the table reaches the middle."""
    stage = family_plants(40, seed=1)[0]["stage 22"]
    assert stage.coil_inductance_h / stage.coil_resistance_ohm > 0.05
    assert stage.static_friction_n > 1.25 * stage.coulomb_friction_n
    sim = SimulatedStage(stage, seed=0, initial_position_m=0.0)
    config = cmd.ServoConfig.for_sensor(stage.sensor_min_m, stage.sensor_max_m)
    run = Commissioning.lockstep(sim, config)
    middle = 0.5 * (config.soft_min_m + config.soft_max_m)
    shots = run.centre(middle)
    assert abs(run.bench.position_m - middle) <= 60e-6
    for shot in shots:
        x = shot["trace"].arrays()[0]
        assert abs(x[-1] - x[0]) < cm.ROOM_M["breakaway"], (x[0], x[-1])
