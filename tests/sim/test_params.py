"""The plant parameter set: the reference values of spec/stage.md, TOML overrides, validation."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from sim import ParameterError, StageParams

# The parameter table of spec/stage.md, typed in from the spec (not from the code).
STAGE_MD_TABLE = {
    "shaft_mass_kg": 0.063,
    "table_mass_kg": 0.881,
    "vcm_damping_ns_per_m": 1.778,
    "coil_inductance_h": 0.094,
    "coil_resistance_ohm": 3.657,
    "force_constant_n_per_a": 4.029,
    "back_emf_constant_vs_per_m": 4.029,
    "preload_n": 10.0,
    "pzt_stiffness_n_per_m": 5.0e7,
    "pzt_damping_ratio": 0.05,
    "pzt_stroke_m_per_v": 1.16e-7,
    "pzt_edge_s": 20e-6,
    "bristle_stiffness_n_per_m": 1.5e6,
    "viscous_friction_ns_per_m": 0.4,
    "coulomb_friction_n": 2.5,
    "static_friction_n": 3.0,
    "stribeck_velocity_m_per_s": 1e-3,
    "breakaway_ratio": 0.9,
    "sensor_noise_m": 2e-9,
}


@pytest.mark.parametrize(("key", "value"), sorted(STAGE_MD_TABLE.items()))
def test_reference_equals_the_stage_md_table(key: str, value: float) -> None:
    assert getattr(StageParams.reference(), key) == pytest.approx(value, rel=1e-12)


def test_reference_derived_dampings_match_stage_md() -> None:
    p = StageParams.reference()
    # c_s = 2 zeta sqrt(k_s m M / (m + M)), zeta = 0.05: "about 171"
    c_s = 2 * 0.05 * math.sqrt(5.0e7 * 0.063 * 0.881 / (0.063 + 0.881))
    assert p.pzt_damping_ns_per_m == pytest.approx(c_s, rel=1e-12)
    assert p.pzt_damping_ns_per_m == pytest.approx(171.5, abs=0.5)
    # sigma1 = sqrt(sigma0 (m + M)): "about 1190"
    assert p.bristle_damping_ns_per_m == pytest.approx(math.sqrt(1.5e6 * 0.944), rel=1e-12)
    assert p.bristle_damping_ns_per_m == pytest.approx(1190, abs=1)


def test_reference_defaults_to_elasto_plastic_and_the_stage_md_electronics() -> None:
    p = StageParams.reference()
    assert p.friction_model == "elasto-plastic"
    assert p.sensor_resolution_m == pytest.approx(10e-9)
    assert (p.sensor_min_m, p.sensor_max_m) == pytest.approx((-10e-6, 490e-6))
    assert p.current_resolution_a == pytest.approx(5e-3)
    assert p.vcm_current_limit_a == pytest.approx(10.0)
    assert p.dac_bits == 16
    assert p.vcm_dac_range_v * p.vcm_amplifier_gain == pytest.approx(10.0)
    assert p.pzt_dac_range_v * p.pzt_amplifier_gain == pytest.approx(150.0)
    # the zba_ratio must exceed the hold thrust over F_c (2.2 / 2.5 = 0.88)
    assert p.breakaway_ratio > 2.2 / p.coulomb_friction_n


def test_every_interface_key_is_a_field() -> None:
    interface_keys = [*STAGE_MD_TABLE, "friction_model", "bristle_damping_ns_per_m"]
    assert set(interface_keys) <= set(StageParams.keys())


def test_params_are_frozen() -> None:
    p = StageParams.reference()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.table_mass_kg = 2.0  # type: ignore[misc]
    assert StageParams.reference().table_mass_kg == pytest.approx(0.881)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "plant.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_from_toml_overrides_only_the_given_keys(tmp_path: Path) -> None:
    path = _write(tmp_path, 'table_mass_kg = 1.2\nfriction_model = "lugre"\npreload_n = 12\n')
    p = StageParams.from_toml(path)
    assert p.table_mass_kg == pytest.approx(1.2)
    assert p.friction_model == "lugre"
    assert p.preload_n == pytest.approx(12.0)
    assert isinstance(p.preload_n, float)
    ref = StageParams.reference()
    for key in ref.as_dict():
        if key not in ("table_mass_kg", "friction_model", "preload_n"):
            assert getattr(p, key) == getattr(ref, key), key


def test_empty_toml_is_the_reference(tmp_path: Path) -> None:
    assert StageParams.from_toml(_write(tmp_path, "")) == StageParams.reference()


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ("table_mas_kg = 1.0", "table_mas_kg"),  # unknown key (typo)
        ('coulomb_friction_n = "2.5"', "coulomb_friction_n"),  # string for a float
        ("preload_n = true", "preload_n"),  # bool for a float
        ("dac_bits = 16.5", "dac_bits"),  # float for an int
        ("shaft_mass_kg = -0.063", "shaft_mass_kg"),  # negative mass
        ("table_mass_kg = 0", "table_mass_kg"),
        ("coil_resistance_ohm = nan", "coil_resistance_ohm"),
        ("pzt_stiffness_n_per_m = inf", "pzt_stiffness_n_per_m"),
        ("static_friction_n = 2.0", "static_friction_n"),  # F_s < F_c
        ("breakaway_ratio = 0.0", "breakaway_ratio"),
        ("breakaway_ratio = 1.0", "breakaway_ratio"),
        ("breakaway_ratio = 1.5", "breakaway_ratio"),
        ('friction_model = "dahl"', "friction_model"),
        ("sensor_noise_m = -1e-9", "sensor_noise_m"),
        ("[friction]\ncoulomb_friction_n = 2.5", "friction"),
    ],
)
def test_bad_toml_raises_naming_the_key(tmp_path: Path, toml: str, key: str) -> None:
    with pytest.raises(ParameterError) as info:
        StageParams.from_toml(_write(tmp_path, toml + "\n"))
    assert info.value.key == key
    assert repr(key) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_unreadable_or_invalid_toml_is_a_parameter_error(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="cannot read"):
        StageParams.from_toml(tmp_path / "missing.toml")
    with pytest.raises(ParameterError, match="not valid TOML"):
        StageParams.from_toml(_write(tmp_path, "table_mass_kg = = 1\n"))


def test_replace_changes_one_value_and_keeps_the_original() -> None:
    ref = StageParams.reference()
    heavy = ref.replace(table_mass_kg=2.0)
    assert heavy.table_mass_kg == pytest.approx(2.0)
    assert ref.table_mass_kg == pytest.approx(0.881)
    assert heavy.shaft_mass_kg == ref.shaft_mass_kg
    # the derived c_s follows the new masses
    assert heavy.pzt_damping_ns_per_m == pytest.approx(
        2 * 0.05 * math.sqrt(5.0e7 * 0.063 * 2.0 / 2.063), rel=1e-12
    )


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        ({"table_mass_kg": -1.0}, "table_mass_kg"),
        ({"static_friction_n": 2.4}, "static_friction_n"),
        ({"coulomb_friction_n": 3.5}, "static_friction_n"),  # now F_s = 3.0 < F_c
        ({"breakaway_ratio": 1.0}, "breakaway_ratio"),
        ({"friction_model": "LuGre"}, "friction_model"),
        ({"pzt_edge_s": 0.0}, "pzt_edge_s"),
        ({"coil_inductance_h": "0.094"}, "coil_inductance_h"),
        ({"viscous_friction_ns_per_m": float("nan")}, "viscous_friction_ns_per_m"),
        ({"no_such_key": 1.0}, "no_such_key"),
    ],
)
def test_replace_validates(changes: dict[str, object], key: str) -> None:
    with pytest.raises(ParameterError) as info:
        StageParams.reference().replace(**changes)
    assert info.value.key == key
    assert repr(key) in str(info.value)
