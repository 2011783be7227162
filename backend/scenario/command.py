"""`piezo-console scenario`: plan, validate, run, and write the results of a scenario.

Everything is validated before anything runs or is written; output files are written to a
temporary name in the output folder and renamed, so an interrupted run leaves nothing half-written.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from backend.control.model import NominalModel
from backend.control.tunings import CONTROLLER_NAMES
from backend.hardware.sim_stage import Plant
from backend.runtime.commands import ServoConfig
from backend.scenario.report import summary, write_figure, write_telemetry_csv
from backend.scenario.runner import RunResult, paper_targets, random_targets, run_moves, warm_up

MIN_WINDOW_S = 0.3
MAX_WINDOW_S = 60.0
MAX_MOVES = 10_000


class ScenarioError(ValueError):
    """Bad scenario input; the message names the option and the limit."""


@dataclass(frozen=True, slots=True)
class Plan:
    name: str
    targets_m: list[float]
    windows_s: list[float]
    start_m: float


def soft_limits(params: Plant) -> tuple[float, float]:
    config = ServoConfig.for_sensor(params.sensor_min_m, params.sensor_max_m)
    return config.soft_min_m, config.soft_max_m


def plan(
    name: str,
    params: Plant,
    *,
    count: int | None,
    seed: int | None,
    targets_um: str | None,
    window_s: float | None,
    start_um: float | None,
) -> Plan:
    """The targets and windows of a scenario, or a ScenarioError naming what is wrong."""
    lo, hi = soft_limits(params)
    if window_s is not None and not (
        math.isfinite(window_s) and MIN_WINDOW_S <= window_s <= MAX_WINDOW_S
    ):
        raise ScenarioError(
            f"--window-s must be between {MIN_WINDOW_S} and {MAX_WINDOW_S} s, got {window_s}"
        )
    if name == "paper":
        if targets_um is not None or count is not None:
            raise ScenarioError("the paper scenario takes neither --targets nor --count")
        targets, windows = paper_targets()
        if window_s is not None:
            windows = [window_s] * len(targets)
        return Plan(name, targets, windows, 0.0)
    if name == "random":
        if targets_um is not None:
            raise ScenarioError("the random scenario draws its targets; use 'moves' for --targets")
        n = 20 if count is None else count
        if not 1 <= n <= MAX_MOVES:
            raise ScenarioError(f"--count must be between 1 and {MAX_MOVES}, got {n}")
        targets = random_targets(n, 0 if seed is None else seed)
        return Plan(name, targets, [1.5 if window_s is None else window_s] * n, 250e-6)
    if name == "moves":
        if not targets_um:
            raise ScenarioError("the moves scenario needs --targets UM,UM,...")
        targets = []
        for text in targets_um.split(","):
            try:
                value = float(text) * 1e-6
            except ValueError:
                raise ScenarioError(f"--targets: {text.strip()!r} is not a number of um") from None
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ScenarioError(
                    f"--targets: {text.strip()} um is outside the soft limits "
                    f"{lo * 1e6:g} to {hi * 1e6:g} um"
                )
            targets.append(value)
        if len(targets) > MAX_MOVES:
            raise ScenarioError(f"--targets: at most {MAX_MOVES} moves")
        start = 0.0 if start_um is None else start_um * 1e-6
        if not (math.isfinite(start) and lo <= start <= hi):
            raise ScenarioError(
                f"--start-um must lie within the soft limits {lo * 1e6:g} to "
                f"{hi * 1e6:g} um, got {start_um}"
            )
        return Plan(name, targets, [1.5 if window_s is None else window_s] * len(targets), start)
    raise ScenarioError(f"unknown scenario {name!r}; choose paper, random or moves")


def check_controller(name: str) -> None:
    if name not in CONTROLLER_NAMES:
        raise ScenarioError(
            f"--controller must be one of {', '.join(CONTROLLER_NAMES)}, got {name!r}"
        )


def prepare_out(out: str | None) -> Path | None:
    """The output folder, created if needed and proven writable before the run."""
    if out is None:
        return None
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ScenarioError(f"--out {out}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError as exc:
        raise ScenarioError(f"--out {out}: cannot write there ({exc.strerror})") from None
    return path


def _progress(done: int, total: int) -> None:
    if total < 10:
        return
    width = 30
    filled = width * done // total
    end = "\n" if done == total else ""
    print(
        f"\r  moves [{'#' * filled}{'.' * (width - filled)}] {done}/{total}",
        end=end,
        file=sys.stderr,
        flush=True,
    )


def execute(
    p: Plan, controller: str, params: Plant, seed: int, model: NominalModel | None = None
) -> RunResult:
    """`model`: a commissioned stage's (None: the nominal model)."""
    warm_up(params)
    return run_moves(
        controller,
        p.targets_m,
        p.windows_s,
        params=params,
        seed=seed,
        start_m=p.start_m,
        progress=_progress,
        model=model,
    )


def write_outputs(result: RunResult, out: Path, title: str) -> None:
    """telemetry.csv and figure.png, each written to a temporary file and renamed."""
    for name, writer in (("telemetry.csv", write_telemetry_csv), ("figure.png", None)):
        fd, tmp = tempfile.mkstemp(dir=out, prefix=f".{name}-")
        os.close(fd)
        tmp_path = Path(tmp)
        tmp_path.chmod(0o644)
        try:
            if writer is not None:
                writer(result, tmp_path)
            else:
                write_figure(result, tmp_path.with_suffix(".png"), title)
                tmp_path.with_suffix(".png").replace(tmp_path)
            tmp_path.replace(out / name)
        finally:
            tmp_path.unlink(missing_ok=True)
            tmp_path.with_suffix(".png").unlink(missing_ok=True)


def table(result: RunResult, scenario: str) -> str:
    lines = [
        f"scenario {scenario}, controller {result.controller}: {len(result.moves)} moves, "
        f"{result.sim_time_s:.1f} s simulated in {result.wall_time_s:.2f} s "
        f"({result.sim_time_s / result.wall_time_s:.0f}x real time)",
        "   start_um  target_um  rough_s  settle_s  final_nm  true_nm  overshoot_um  pulses",
    ]
    for m in result.moves[:50]:
        rough = f"{m.rough_s:7.3f}" if m.rough_s is not None else "     --"
        settle = f"{m.settle_s:8.3f}" if m.settle_s is not None else "      --"
        lines.append(
            f"  {m.start_um:9.3f}  {m.target_um:9.3f}  {rough}  {settle}  "
            f"{m.final_error_nm:8.1f}  {m.true_final_error_nm:7.1f}  "
            f"{m.overshoot_um:12.3f}  {m.pulses:6d}"
        )
    if len(result.moves) > 50:
        lines.append(f"  ... {len(result.moves) - 50} more (use --json)")
    settled = sum(m.settled for m in result.moves)
    s = summary([m.settle_s for m in result.moves])
    median = f"{s['median']:.3f} s" if s["median"] is not None else "--"
    lines.append(f"settled within 10 nm: {settled}/{len(result.moves)}; median settle {median}")
    return "\n".join(lines)


def as_json(result: RunResult, scenario: str) -> dict[str, Any]:
    return result.as_dict(scenario)
