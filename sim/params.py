"""Plant parameters of the reference stage (spec/stage.md), overridable from a TOML file.

Every field is named as its TOML key, in SI units with the unit in the name. The defaults are the
reference stage; `StageParams.reference()` returns them. Validation happens once, when a parameter
set is built, so the physics never has to check anything.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

GRAVITY_M_PER_S2 = 9.80665
FRICTION_MODELS = ("elasto-plastic", "lugre")

# Normal load at which the friction forces of the reference stage are given: the 0.881 kg table
# plus the 10 N spring preload. Friction forces scale with the normal load of the plant in use.
REFERENCE_NORMAL_LOAD_N = 0.881 * GRAVITY_M_PER_S2 + 10.0


class ParameterError(ValueError):
    """A plant parameter is unknown, of the wrong type, or not physical. Names the key."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"plant parameter {key!r}: {message}")


def _positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def _non_negative(v: float) -> str | None:
    return None if v >= 0 else "must be >= 0"


def _open_unit(v: float) -> str | None:
    return None if 0 < v < 1 else "must lie strictly between 0 and 1"


@dataclass(frozen=True, slots=True)
class StageParams:
    """The physical and electrical parameters of one stage. Immutable; use `replace`."""

    # Mechanics (paper Table 1 and Sec. V)
    shaft_mass_kg: float = 0.063
    table_mass_kg: float = 0.881
    vcm_damping_ns_per_m: float = 1.778
    coil_inductance_h: float = 0.094
    coil_resistance_ohm: float = 3.657
    force_constant_n_per_a: float = 4.029
    back_emf_constant_vs_per_m: float = 4.029
    preload_n: float = 10.0
    # PZT stack in its steel block (catalogue and assumptions of stage.md)
    pzt_stiffness_n_per_m: float = 5.0e7
    pzt_damping_ratio: float = 0.05
    pzt_stroke_m_per_v: float = 1.16e-7
    pzt_edge_s: float = 20e-6
    # Dry friction of the table on its V-groove; forces are at the reference normal load
    friction_model: str = "elasto-plastic"
    bristle_stiffness_n_per_m: float = 1.5e6
    bristle_damping_ns_per_m: float = math.sqrt(1.5e6 * (0.063 + 0.881))
    viscous_friction_ns_per_m: float = 0.4
    coulomb_friction_n: float = 2.5
    static_friction_n: float = 3.0
    stribeck_velocity_m_per_s: float = 1e-3
    breakaway_ratio: float = 0.9
    # Sensor and drive electronics
    sensor_noise_m: float = 2e-9
    sensor_resolution_m: float = 10e-9
    sensor_min_m: float = -10e-6
    sensor_max_m: float = 490e-6
    current_resolution_a: float = 5e-3
    current_noise_a: float = 0.0
    dac_bits: int = 16
    vcm_dac_range_v: float = 10.0
    vcm_amplifier_gain: float = 1.0
    vcm_current_limit_a: float = 10.0
    pzt_dac_range_v: float = 10.0
    pzt_amplifier_gain: float = 15.0

    _RULES: ClassVar[dict[str, Any]] = {
        "shaft_mass_kg": _positive,
        "table_mass_kg": _positive,
        "vcm_damping_ns_per_m": _non_negative,
        "coil_inductance_h": _positive,
        "coil_resistance_ohm": _positive,
        "force_constant_n_per_a": _positive,
        "back_emf_constant_vs_per_m": _non_negative,
        "preload_n": _non_negative,
        "pzt_stiffness_n_per_m": _positive,
        "pzt_damping_ratio": _non_negative,
        "pzt_stroke_m_per_v": _positive,
        "pzt_edge_s": lambda v: None if 0 < v <= 1e-3 else "must be > 0 and <= 1e-3 s",
        "bristle_stiffness_n_per_m": _positive,
        "bristle_damping_ns_per_m": _non_negative,
        "viscous_friction_ns_per_m": _non_negative,
        "coulomb_friction_n": _positive,
        "static_friction_n": _positive,
        "stribeck_velocity_m_per_s": _positive,
        "breakaway_ratio": _open_unit,
        "sensor_noise_m": _non_negative,
        "sensor_resolution_m": _positive,
        "sensor_min_m": lambda v: None,
        "sensor_max_m": lambda v: None,
        "current_resolution_a": _positive,
        "current_noise_a": _non_negative,
        "dac_bits": lambda v: None if 8 <= v <= 24 else "must be between 8 and 24",
        "vcm_dac_range_v": _positive,
        "vcm_amplifier_gain": _positive,
        "vcm_current_limit_a": _positive,
        "pzt_dac_range_v": _positive,
        "pzt_amplifier_gain": _positive,
    }

    _vector: NDArray[np.float64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name.startswith("_"):
                continue
            value = getattr(self, f.name)
            if f.name == "friction_model":
                if value not in FRICTION_MODELS:
                    raise ParameterError(f.name, f"must be one of {FRICTION_MODELS}, got {value!r}")
                continue
            want_int = f.type in ("int", int)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                kind = "an integer" if want_int else "a number"
                raise ParameterError(f.name, f"must be {kind}, got {type(value).__name__}")
            if want_int and not isinstance(value, int):
                raise ParameterError(f.name, f"must be an integer, got {value!r}")
            if not math.isfinite(value):
                raise ParameterError(f.name, f"must be finite, got {value!r}")
            problem = self._RULES[f.name](value)
            if problem:
                raise ParameterError(f.name, f"{problem}, got {value!r}")
            if not want_int:
                object.__setattr__(self, f.name, float(value))
        if self.static_friction_n < self.coulomb_friction_n:
            raise ParameterError(
                "static_friction_n",
                f"must be >= coulomb_friction_n ({self.coulomb_friction_n}), "
                f"got {self.static_friction_n}",
            )
        if self.sensor_max_m <= self.sensor_min_m:
            raise ParameterError("sensor_max_m", "must be greater than sensor_min_m")
        object.__setattr__(self, "_vector", _pack(self))

    @classmethod
    def reference(cls) -> StageParams:
        """The reference stage of spec/stage.md."""
        return cls()

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls) if not f.name.startswith("_"))

    @classmethod
    def from_mapping(cls, values: dict[str, Any]) -> StageParams:
        known = set(cls.keys())
        for key in values:
            if key not in known:
                raise ParameterError(key, "unknown key")
        return cls(**values)

    @classmethod
    def from_toml(cls, path: str | Path) -> StageParams:
        """Reference values overridden by the keys of a TOML file (all optional)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ParameterError("<file>", f"cannot read {path}: {exc.strerror}") from exc
        try:
            values = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ParameterError("<file>", f"{path} is not valid TOML: {exc}") from exc
        for key, value in values.items():
            if isinstance(value, dict):
                raise ParameterError(key, "tables are not allowed; use top-level keys")
        return cls.from_mapping(values)

    def replace(self, **changes: Any) -> StageParams:
        """A copy with some fields changed, validated like any other parameter set."""
        return self.from_mapping({**self.as_dict(), **changes})

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.keys()}

    # Quantities derived from the parameters, used by the physics and by controller design.
    @property
    def pzt_damping_ns_per_m(self) -> float:
        m, big_m = self.shaft_mass_kg, self.table_mass_kg
        reduced = m * big_m / (m + big_m)
        return 2.0 * self.pzt_damping_ratio * math.sqrt(self.pzt_stiffness_n_per_m * reduced)

    @property
    def friction_scale(self) -> float:
        """Normal load over the reference normal load: scales the friction forces."""
        normal = self.table_mass_kg * GRAVITY_M_PER_S2 + self.preload_n
        return normal / REFERENCE_NORMAL_LOAD_N

    @property
    def vector(self) -> NDArray[np.float64]:
        """The physics parameters packed for the compiled core (see sim.physics for the layout)."""
        return self._vector


# Layout of the packed parameter vector read by the compiled physics.
P_M_SHAFT, P_M_TABLE, P_C, P_L, P_R, P_KV, P_KM = 0, 1, 2, 3, 4, 5, 6
P_KS, P_CS, P_D = 7, 8, 9
P_MODEL, P_S0, P_S1, P_S2, P_FC, P_FS, P_VS, P_ZBA = 10, 11, 12, 13, 14, 15, 16, 17
P_VLIM, P_ILIM = 18, 19
P_SIZE = 20


def _pack(p: StageParams) -> NDArray[np.float64]:
    v = np.zeros(P_SIZE)
    v[P_M_SHAFT] = p.shaft_mass_kg
    v[P_M_TABLE] = p.table_mass_kg
    v[P_C] = p.vcm_damping_ns_per_m
    v[P_L] = p.coil_inductance_h
    v[P_R] = p.coil_resistance_ohm
    v[P_KV] = p.force_constant_n_per_a
    v[P_KM] = p.back_emf_constant_vs_per_m
    v[P_KS] = p.pzt_stiffness_n_per_m
    v[P_CS] = p.pzt_damping_ns_per_m
    v[P_D] = p.pzt_stroke_m_per_v
    v[P_MODEL] = FRICTION_MODELS.index(p.friction_model)
    v[P_S0] = p.bristle_stiffness_n_per_m
    v[P_S1] = p.bristle_damping_ns_per_m
    v[P_S2] = p.viscous_friction_ns_per_m
    v[P_FC] = p.coulomb_friction_n * p.friction_scale
    v[P_FS] = p.static_friction_n * p.friction_scale
    v[P_VS] = p.stribeck_velocity_m_per_s
    v[P_ZBA] = p.breakaway_ratio
    v[P_VLIM] = p.vcm_dac_range_v * p.vcm_amplifier_gain
    v[P_ILIM] = p.vcm_current_limit_a
    v.flags.writeable = False
    return v
