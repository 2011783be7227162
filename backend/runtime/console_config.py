"""The axes of a console, from `console.toml`: one table per axis, named by its key, in the order
given.

    [axes.x]
    stage = "sim"                    # or "tcp://HOST:PORT", "serial:///dev/X"
    [axes.y]
    stage = "sim"
    plant = "heavy.toml"             # a plant parameter file, relative to console.toml
    soft_min_um = 10.0               # limits, tolerance_nm, controller, seed, ...
    [store]                          # optional; the command line's flags win
    keep_mb = 5000                   # retention: MB of telemetry, days (0: no limit)
    keep_days = 90
    url = "postgresql://..."         # the index in PostgreSQL (default: SQLite)
    console_name = "bench-3"

Every mistake is a `ConfigError` naming the key (`axes.y.soft_min_um`) and what is allowed; the
console does not start on a file it does not fully understand.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from backend.control.model import NominalModel
from backend.control.stage_profile import ProfileError, load_profile, model_from_profile
from backend.control.tunings import CONTROLLER_NAMES
from backend.hardware.sim_stage import PlantError, load_plant
from backend.hardware.transport import transport_for
from backend.runtime.commands import HORIZON_MS, SETTING_LIMITS, ServoConfig
from backend.runtime.worker import StageSpec

AXIS_NAME = re.compile(r"[a-z][a-z0-9_]{0,15}")
MAX_AXES = 8

# key: (type, unit or meaning shown in errors)
AXIS_KEYS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "stage": (str, '"sim", "tcp://HOST:PORT" or "serial:///dev/X"'),
    "plant": (str, "a plant parameter file (TOML)"),
    "profile": (str, "a stage profile from `piezo-console commission` (TOML)"),
    "seed": (int, "the simulated sensor's noise seed"),
    "horizon_ms": (
        int,
        f"ms of commands a board on its own clock gets ahead, {HORIZON_MS.low:g}.."
        f"{HORIZON_MS.high:g} (default: the link's)",
    ),
    "soft_min_um": ((int, float), "um"),
    "soft_max_um": ((int, float), "um"),
    **{
        key: ((int, float), f"{limit.unit}, {limit.low:g}..{limit.high:g}")
        for key, limit in SETTING_LIMITS.items()
    },
    "controller": (str, " or ".join(CONTROLLER_NAMES)),
}


# The [store] table: key: (type, meaning shown in errors).
STORE_KEYS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "keep_mb": ((int, float), "MB of telemetry kept, 0 or more (0: no limit)"),
    "keep_days": ((int, float), "days telemetry is kept, 0 or more (0: no limit)"),
    "url": (str, '"postgresql://user:password@host:port/db"'),
    "console_name": (str, "this console's name in a shared store"),
}


class ConfigError(ValueError):
    """A console.toml (or a command line) the console cannot start on; the text names the key."""


@dataclass(frozen=True, slots=True)
class AxisSpec:
    """What the console needs to bring up one axis."""

    name: str
    stage: StageSpec
    sensor_range_m: tuple[float, float]
    config: ServoConfig
    model: NominalModel | None = None  # from a profile; None: the nominal model
    model_source: str = "nominal"  # what the controller is built on, as /axes says it

    @classmethod
    def build(
        cls,
        name: str,
        stage_url: str = "sim",
        plant_path: str | Path | None = None,
        seed: int = 0,
        horizon_ms: int | None = None,
        settings: dict[str, Any] | None = None,
        where: str = "",
        profile_path: str | Path | None = None,
    ) -> AxisSpec:
        """One axis from its settings; `where` prefixes the key in errors: `axes.y.` in a
        console.toml, `--` on the command line (then spelt as options are)."""

        def key(name: str) -> str:
            return f"--{name.replace('_', '-')}" if where == "--" else f"{where}{name}"

        if stage_url != "sim":
            check_stage_url(stage_url, key("stage"))
        problem = None if horizon_ms is None else HORIZON_MS.problem(key("horizon_ms"), horizon_ms)
        if problem is not None:
            raise ConfigError(problem)
        try:
            params = load_plant(None if plant_path is None else str(plant_path))
        except PlantError as exc:
            raise ConfigError(f"{key('plant')} {plant_path}: {exc}") from None
        lo, hi = params.sensor_min_m, params.sensor_max_m
        config = ServoConfig.for_sensor(lo, hi)
        config = _servo_config(config, settings or {}, (lo, hi), where)
        stage = StageSpec(
            url=stage_url,
            plant=params.as_dict() if plant_path is not None else None,
            seed=seed,
            horizon_ticks=horizon_ms,
        )
        model = None
        source = "nominal"
        if profile_path is not None:
            try:
                profile = load_profile(profile_path)
            except ProfileError as exc:
                raise ConfigError(f"{key('profile')}: {exc}") from None
            model = model_from_profile(profile)
            source = f"profile {profile_path} ({profile.model} model, {profile.created})"
        return cls(name, stage, (lo, hi), config, model, source)


def _servo_config(
    config: ServoConfig, s: dict[str, Any], sensor: tuple[float, float], where: str
) -> ServoConfig:
    values = {
        "soft_min_m": s.get("soft_min_um", config.soft_min_m * 1e6) * 1e-6,
        "soft_max_m": s.get("soft_max_um", config.soft_max_m * 1e6) * 1e-6,
        "tolerance_m": s.get("tolerance_nm", config.tolerance_m * 1e9) * 1e-9,
        "move_timeout_s": s.get("move_timeout_s", config.move_timeout_s),
        "following_error_m": s.get("following_error_um", config.following_error_m * 1e6) * 1e-6,
        "controller": s.get("controller", config.controller),
    }
    lo, hi = sensor
    for key in ("soft_min_um", "soft_max_um"):
        value = values[key.replace("_um", "_m")]
        if not lo - 1e-12 <= value <= hi + 1e-12:
            raise ConfigError(
                f"{where}{key} must lie within the sensor's range "
                f"{lo * 1e6:g}..{hi * 1e6:g} um, got {value * 1e6:g}"
            )
    if values["soft_min_m"] >= values["soft_max_m"]:
        raise ConfigError(
            f"{where}soft_min_um ({values['soft_min_m'] * 1e6:g}) must be below "
            f"soft_max_um ({values['soft_max_m'] * 1e6:g})"
        )
    given = {
        "tolerance_nm": values["tolerance_m"] * 1e9,
        "move_timeout_s": values["move_timeout_s"],
        "following_error_um": values["following_error_m"] * 1e6,
    }
    for key, value in given.items():
        problem = SETTING_LIMITS[key].problem(f"{where}{key}", value)
        if problem is not None:
            raise ConfigError(problem)
    if values["controller"] not in CONTROLLER_NAMES:
        raise ConfigError(
            f"{where}controller must be one of {', '.join(CONTROLLER_NAMES)}, "
            f"got {values['controller']!r}"
        )
    return ServoConfig(**values)


def check_stage_url(url: str, key: str = "--stage") -> None:
    """A board's URL, checked for its form before any process starts."""
    try:
        transport_for(url)
    except ValueError as exc:
        raise ConfigError(f"{key} {exc}") from None


def _endpoint(url: str) -> str | None:
    """What two axes may not share: a board's TCP endpoint or serial device."""
    if url.startswith("tcp://"):
        host, _, port = url[len("tcp://") :].rpartition(":")
        host = {"localhost": "127.0.0.1", "[::1]": "127.0.0.1", "::1": "127.0.0.1"}.get(host, host)
        return f"tcp {host}:{port}"
    if url.startswith("serial://"):
        return f"serial {url[len('serial://') :]}"
    return None


def _read(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"--config {path}: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        twice = re.match(r"Cannot declare \((.*)\) twice", str(exc))
        if twice:  # a table declared twice: name it as the file spells it
            name = ".".join(part.strip(" '\"") for part in twice.group(1).split(","))
            raise ConfigError(f"{path}: {name} is given twice ({exc})") from None
        raise ConfigError(f"--config {path}: {exc}") from None


def load_store_settings(path: str | Path) -> dict[str, Any]:
    """The [store] table of a console.toml (keep_mb, keep_days, url, console_name), checked;
    empty when there is none."""
    path = Path(path)
    table = _read(path).get("store", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: store must be a table ([store])")
    for key, value in table.items():
        if key not in STORE_KEYS:
            raise ConfigError(f"{path}: unknown key store.{key} (known: {', '.join(STORE_KEYS)})")
        kind, meaning = STORE_KEYS[key]
        if isinstance(value, bool) or not isinstance(value, kind):
            raise ConfigError(f"{path}: store.{key} must be {meaning}, got {value!r}")
        if isinstance(value, (int, float)) and not 0.0 <= value < math.inf:
            raise ConfigError(f"{path}: store.{key} must be {meaning}, got {value!r}")
    return dict(table)


def load_console_config(path: str | Path, horizon_ms: int | None = None) -> list[AxisSpec]:
    """The axes of a console.toml, in the order the file gives them."""
    path = Path(path)
    data = _read(path)
    for key in data:
        if key not in ("axes", "store"):
            raise ConfigError(
                f"{path}: unknown key {key!r} (give [axes.NAME] tables, and a [store] table)"
            )
    axes = data.get("axes")
    if not isinstance(axes, dict) or not axes:
        raise ConfigError(f"{path}: no axes (give one table per axis: [axes.x], [axes.y], ...)")
    if len(axes) > MAX_AXES:
        raise ConfigError(f"{path}: at most {MAX_AXES} axes, got {len(axes)}")
    specs: list[AxisSpec] = []
    endpoints: dict[str, str] = {}
    for name, table in axes.items():
        where = f"axes.{name}."
        if not AXIS_NAME.fullmatch(name):
            raise ConfigError(
                f"{path}: axes.{name}: an axis name is a lower-case letter, then up to 15 "
                "lower-case letters, digits or _"
            )
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: axes.{name} must be a table ([axes.{name}])")
        for key, value in table.items():
            if key not in AXIS_KEYS:
                raise ConfigError(
                    f"{path}: unknown key {where}{key} (known: {', '.join(AXIS_KEYS)})"
                )
            kind, meaning = AXIS_KEYS[key]
            wrong_bool = isinstance(value, bool)
            if wrong_bool or not isinstance(value, kind):
                raise ConfigError(f"{path}: {where}{key} must be {meaning}, got {value!r}")
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{path}: {where}{key} must be a finite number, got {value}")
        stage_url = table.get("stage", "sim")
        endpoint = _endpoint(stage_url)
        if endpoint is not None:
            if endpoint in endpoints:
                raise ConfigError(
                    f"{path}: {where}stage {stage_url} is also axes.{endpoints[endpoint]}'s "
                    "stage: each axis needs a board (port) of its own"
                )
            endpoints[endpoint] = name
        plant = table.get("plant")
        plant_path = (path.parent / plant) if plant is not None else None
        if plant_path is not None and not plant_path.is_file():
            raise ConfigError(f"{path}: {where}plant {plant}: no such file ({plant_path})")
        profile = table.get("profile")
        profile_path = (path.parent / profile) if profile is not None else None
        try:
            specs.append(
                AxisSpec.build(
                    name,
                    stage_url,
                    plant_path,
                    seed=table.get("seed", len(specs)),
                    horizon_ms=table.get("horizon_ms", horizon_ms),
                    settings=table,
                    where=where,
                    profile_path=profile_path,
                )
            )
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    return specs
