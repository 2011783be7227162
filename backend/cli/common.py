"""What every command of `piezo-console` shares: the parser whose errors are one line, the
usage error (exit status 2), the environment variables the console reads, ranged values, and
the plant and profile files."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any, NoReturn


class Parser(argparse.ArgumentParser):
    """argparse, but errors are one line: 'piezo-console: error: ...'."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"piezo-console: error: {message}\n")


class UsageError(Exception):
    """Bad input found after parsing (a plant file, a value): exit status 2, one line."""


# The environment variables the console reads, each the fallback of a flag: read here only.
DATA_ENV = "PIEZO_CONSOLE_DATA"
TOKEN_ENV = "PIEZO_CONSOLE_TOKEN"
STORE_ENV = "PIEZO_CONSOLE_STORE"


def token(flag: str | None = None) -> str | None:
    """The API token: the flag's, else PIEZO_CONSOLE_TOKEN's; "" is no token."""
    return flag or os.environ.get(TOKEN_ENV) or None


def store_url(flag: str | None) -> str | None:
    """The store's URL: the flag's, else PIEZO_CONSOLE_STORE's (None: not given)."""
    return flag or os.environ.get(STORE_ENV) or None


def data_dir(given: str | None) -> tuple[Path, str]:
    """Where the console keeps its data, and what said so: --data-dir, else PIEZO_CONSOLE_DATA,
    else the platform's user data directory (never the directory the server was started in)."""
    if given:
        return Path(given).expanduser().resolve(), "--data-dir"
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env).expanduser().resolve(), DATA_ENV
    import platformdirs

    return Path(platformdirs.user_data_dir("piezo-console", appauthor=False)), "data directory"


def print_json_or_table(result: dict[str, Any], as_json: bool, table: str) -> None:
    if as_json:
        print(json.dumps(result, indent=2, default=float))
    else:
        print(table)


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def in_range(flag: str, value: float, lo: float, hi: float, what: str = "") -> None:
    """A value outside [lo, hi] is a UsageError naming the flag, its range and the value:
    "--count must be 5..1000, got 3" ("..1000 stages, got" with what="stages")."""
    if not lo <= value <= hi:
        unit = f" {what}" if what else ""
        raise UsageError(f"{flag} must be {_number(lo)}..{_number(hi)}{unit}, got {_number(value)}")


def non_negative(text: str) -> float:
    """An argparse type: a number, 0 or more (0: no limit)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}: must be 0 or more (0: no limit)")
    return value


def load_plant(path: str | None) -> Any:
    from backend.hardware.sim_stage import PlantError
    from backend.hardware.sim_stage import load_plant as load

    try:
        return load(path)
    except PlantError as exc:
        raise UsageError(f"--plant {path}: {exc}") from None


def load_profile_model(path: str | None) -> Any:
    from backend.control.stage_profile import ProfileError, load_profile, model_from_profile

    if path is None:
        return None
    try:
        return model_from_profile(load_profile(path))
    except ProfileError as exc:
        raise UsageError(f"--profile: {exc}") from None


def add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
