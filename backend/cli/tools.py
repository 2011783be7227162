"""`piezo-console scenario` and `identify`: the paper's experiments in simulated time (moves
with their settle times and figures; the VCM's identification)."""

from __future__ import annotations

import argparse
from typing import Any

from backend.cli.common import (
    UsageError,
    load_plant,
    load_profile_model,
    print_json_or_table,
)


def scenario(args: argparse.Namespace) -> int:
    from backend.scenario import command

    params = load_plant(args.plant)
    try:
        command.check_controller(args.controller)
        plan = command.plan(
            args.scenario,
            params,
            count=args.count,
            seed=args.seed,
            targets_um=args.targets,
            window_s=args.window_s,
            start_um=args.start_um,
        )
        out = command.prepare_out(args.out)
    except command.ScenarioError as exc:
        raise UsageError(str(exc)) from None
    model = load_profile_model(args.profile)
    result = command.execute(plan, args.controller, params, seed=args.seed or 0, model=model)
    if out is not None:
        command.write_outputs(
            result, out, f"{args.scenario} scenario, {args.controller} controller"
        )
    print_json_or_table(
        command.as_json(result, args.scenario), args.json, command.table(result, args.scenario)
    )
    return 0


def identify(args: argparse.Namespace) -> int:
    from backend.scenario.identify import identify

    params = load_plant(args.plant)
    result = identify(
        params, seed=args.seed, current_noise_a=None if params.current_noise_a > 0 else 2e-3
    )
    lines = [
        "VCM identification (paper Sec. VI.A): shaft alone, multisine voltage, RLS",
        f"  {'parameter':<28} {'identified':>12} {'true':>12} {'error':>8}",
    ]
    for key, value in result["identified"].items():
        lines.append(
            f"  {key:<28} {value:12.6g} {result['true'][key]:12.6g} "
            f"{100 * result['relative_error'][key]:7.3f}%"
        )
    worst = max(result["relative_error"].values())
    lines.append(f"  worst relative error {100 * worst:.3f}%  [issue: <= 2%]")
    print_json_or_table(result, args.json, "\n".join(lines))
    return 0


def register(sub: Any) -> None:
    scen = sub.add_parser(
        "scenario",
        help="run a scenario in simulated time (settle time to the tolerance, final error)",
    )
    scen.add_argument("scenario", help="paper, random or moves")
    scen.add_argument("--plant", metavar="FILE", help="plant parameter file (TOML)")
    scen.add_argument("--controller", default="hybrid", help="hybrid (default), paper or pid")
    scen.add_argument("--count", type=int, help="random: number of moves (default 20)")
    scen.add_argument("--seed", type=int, help="random: target seed (default 0); also noise")
    scen.add_argument("--targets", metavar="UM,UM,...", help="moves: targets in um")
    scen.add_argument("--start-um", type=float, help="moves: start position (default 0 um)")
    scen.add_argument("--window-s", type=float, help="seconds per move (default 1.5; paper 2.5)")
    scen.add_argument("--json", action="store_true", help="print one JSON object")
    scen.add_argument(
        "--profile", metavar="FILE", help="a stage profile: the controller is built on it"
    )
    scen.add_argument("--out", metavar="DIR", help="write telemetry.csv and figure.png here")
    scen.set_defaults(run=scenario)

    ident = sub.add_parser("identify", help="identify the VCM parameters (paper Sec. VI.A)")
    ident.add_argument("--plant", metavar="FILE", help="plant parameter file (TOML)")
    ident.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    ident.add_argument("--json", action="store_true", help="print one JSON object")
    ident.set_defaults(run=identify)
