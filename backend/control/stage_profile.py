"""A stage's profile: what commissioning measured on it, each value with its uncertainty, and the
model of the stage the controller is built from.

The file is TOML, versioned:

    version = 1
    created = "2026-12-18T17:40:00+00:00"
    stage = "simulator, plant heavy.toml"
    controller = "hybrid"
    stage_time_s = 17.9          # how long commissioning drove the stage
    [measured.total_mass_kg]
    value = 1.46
    uncertainty = 0.004
    unit = "kg"
    source = "measured"
    [measured.pzt_step_gain_forward_m]
    value = 2.2e-10
    uncertainty = 0.0
    unit = "m/V^1.5"
    source = "nominal"           # not measured within the budget: the nominal value stays
    reason = "not measured in 3 pulse series: ... is a poor fit (76 % uncertain, ...)"
    ...

Values a profile does not carry (the Stribeck velocity, the VCM's damping, the sensor's range),
and those marked nominal, stay the nominal model's. A file without `source` keys (written
before them) reads as all measured.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from backend.control.commissioning import Measured
from backend.control.model import NominalModel
from backend.control.switching import TUNABLE

PROFILE_VERSION = 1
PROFILE_KEYS = {
    "version",
    "created",
    "stage",
    "controller",
    "stage_time_s",
    "model",
    "validation",
    "measured",
    "gains",
}
MODEL_CHOICES = ("commissioned", "nominal")
MEASURED_KEYS = {"value", "uncertainty", "unit", "source", "reason"}
SOURCES = ("measured", "nominal")


class ProfileError(ValueError):
    """A profile the console cannot use; the text names the file and the key."""


@dataclass(frozen=True, slots=True)
class StageProfile:
    created: str
    stage: str
    controller: str
    stage_time_s: float
    measured: dict[str, Measured] = field(default_factory=dict)
    # "commissioned": the controller is built on the measured model; "nominal": validation
    # found it worse than the nominal model, which stays (rolled back).
    model: str = "commissioned"
    validation: dict[str, Any] = field(default_factory=dict)
    # The controller's parameters chosen for this stage (backend.runtime.tune), by name.
    gains: dict[str, float] = field(default_factory=dict)
    version: int = PROFILE_VERSION

    def to_toml(self) -> str:
        doc: dict[str, Any] = {
            "version": self.version,
            "created": self.created,
            "stage": self.stage,
            "controller": self.controller,
            "stage_time_s": round(self.stage_time_s, 3),
            "model": self.model,
            "validation": self.validation,
            "gains": self.gains,
            "measured": {k: m.as_dict() for k, m in self.measured.items()},
        }
        return tomli_w.dumps(doc)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml())


def load_profile(path: str | Path) -> StageProfile:
    """Read and check a profile; ProfileError names the file and the key at fault."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ProfileError(f"profile {p}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"profile {p}: not TOML: {exc}") from None
    unknown = sorted(set(doc) - PROFILE_KEYS)
    if unknown:
        raise ProfileError(f"profile {p}: unknown key {unknown[0]!r}")
    if doc.get("version") != PROFILE_VERSION:
        raise ProfileError(
            f"profile {p}: version must be {PROFILE_VERSION}, got {doc.get('version')!r}"
        )
    model = doc.get("model", "commissioned")
    if model not in MODEL_CHOICES:
        raise ProfileError(f"profile {p}: model must be one of {', '.join(MODEL_CHOICES)}")
    measured: dict[str, Measured] = {}
    table = doc.get("measured", {})
    if not isinstance(table, dict):
        raise ProfileError(f"profile {p}: measured must be a table")
    for key, entry in table.items():
        if key not in MODEL_FIELDS and key not in INFORMATIVE:
            raise ProfileError(f"profile {p}: measured.{key}: not a measured quantity")
        if not isinstance(entry, dict) or set(entry) - MEASURED_KEYS or "value" not in entry:
            raise ProfileError(f"profile {p}: measured.{key} needs value, uncertainty, unit")
        value = entry["value"]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProfileError(f"profile {p}: measured.{key}.value must be a number")
        if not math.isfinite(value) or (key in POSITIVE and value <= 0.0):
            raise ProfileError(f"profile {p}: measured.{key}.value must be > 0, got {value}")
        source = entry.get("source", "measured")
        if source not in SOURCES:
            raise ProfileError(
                f"profile {p}: measured.{key}.source must be one of {', '.join(SOURCES)}"
            )
        measured[key] = Measured(
            float(value),
            float(entry.get("uncertainty", 0.0)),
            str(entry.get("unit", "")),
            source=source,
            reason=str(entry.get("reason", "")),
        )
    gains = doc.get("gains", {})
    if not isinstance(gains, dict):
        raise ProfileError(f"profile {p}: gains must be a table")
    for name, value in gains.items():
        if name not in TUNABLE:
            raise ProfileError(f"profile {p}: gains.{name}: not a tunable parameter")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0.0:
            raise ProfileError(f"profile {p}: gains.{name} must be a number > 0, got {value!r}")
    try:
        return StageProfile(
            created=str(doc.get("created", "")),
            stage=str(doc.get("stage", "")),
            controller=str(doc.get("controller", "hybrid")),
            stage_time_s=float(doc.get("stage_time_s", 0.0)),
            measured=measured,
            model=model,
            validation=dict(doc.get("validation", {})),
            gains={k: float(v) for k, v in gains.items()},
        )
    except (TypeError, ValueError) as exc:
        raise ProfileError(f"profile {p}: {exc}") from None


# A measured key -> how it sets the model: a field (the mean where a key has two directions).
MODEL_FIELDS = {
    "total_mass_kg": "total_mass_kg",
    "coil_resistance_ohm": "resistance_ohm",
    "coil_inductance_h": "inductance_h",
    "force_constant_n_per_a": "force_constant_n_per_a",
    "vcm_damping_ns_per_m": "damping_ns_per_m",
    "back_emf_constant_vs_per_m": "back_emf_vs_per_m",
    "kinetic_friction_forward_n": "coulomb_friction_n",
    "kinetic_friction_backward_n": "coulomb_friction_n",
    "static_friction_forward_n": "static_friction_n",
    "static_friction_backward_n": "static_friction_n",
    "presliding_stiffness_forward_n_per_m": "bristle_stiffness_n_per_m",
    "presliding_stiffness_backward_n_per_m": "bristle_stiffness_n_per_m",
    "pzt_step_gain_forward_m": "pzt_step_gain_m",
    "pzt_step_gain_backward_m": "pzt_step_gain_m",
    "pzt_threshold_forward_v": "pzt_threshold_v",
    "pzt_threshold_backward_v": "pzt_threshold_v",
}
INFORMATIVE = {
    "shaft_mass_kg",
    "sensor_noise_m",
    "sensor_resolution_m",
    "current_offset_a",
    "pzt_step_spread_forward",
    "pzt_step_spread_backward",
}
POSITIVE = set(MODEL_FIELDS) - {"pzt_threshold_forward_v", "pzt_threshold_backward_v"}


def model_from_profile(profile: StageProfile, base: NominalModel | None = None) -> NominalModel:
    """The nominal model with every quantity the profile measured put in (two directions
    averaged); the rest stays the base's (the reference by default)."""
    model = base or NominalModel.reference()
    if profile.model != "commissioned":
        return model
    sums: dict[str, list[float]] = {}
    for key, m in profile.measured.items():
        name = MODEL_FIELDS.get(key)
        if name is not None and m.source == "measured":  # else the base's value stays
            sums.setdefault(name, []).append(m.value)
    changes = {name: sum(v) / len(v) for name, v in sums.items()}
    if changes.get("static_friction_n", math.inf) <= changes.get("coulomb_friction_n", 0.0):
        changes["static_friction_n"] = changes["coulomb_friction_n"] * 1.0001
    gains = tuple(sorted(profile.gains.items()))
    return dataclasses.replace(model, **changes, gains=gains)
