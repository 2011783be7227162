"""`piezo-console bench ...` and `latency`: every benchmark, one table of them (its name, what
it measures, its arguments, its run). Each prints its figures as a table, or with --json as one
JSON object; bad arguments exit with status 2 before anything runs."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from backend.cli.common import (
    UsageError,
    add_json,
    in_range,
    load_plant,
    load_profile_model,
    print_json_or_table,
    token,
)


def _say(what: str) -> None:
    print(f"  ... {what}", file=sys.stderr, flush=True)


def _horizon(value: int | None) -> None:
    if value is not None:
        from backend.runtime.commands import HORIZON_MS

        if problem := HORIZON_MS.problem("--horizon-ms", value):
            raise UsageError(problem)


# --- sim -----------------------------------------------------------------------------------
def _sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--no-reference",
        action="store_true",
        help="skip the scipy reference integrations (speed only)",
    )
    p.add_argument(
        "--lsoda-rtol",
        type=float,
        default=1e-6,
        help="LSODA relative tolerance for the comparison (default 1e-6)",
    )


def _sim(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.hardware.sim_stage import benchmark_simulator

    result = benchmark_simulator(radau=not args.no_reference, lsoda_rtol=args.lsoda_rtol)
    lines = [
        f"pattern: {result['pattern']}",
        f"  simulated {result['sim_time_s']:.1f} s in {result['wall_time_s'] * 1e3:.1f} ms "
        f"(median of 5): {result['real_time_factor']:.0f}x real time  [issue: >= 100x]",
    ]
    if "lsoda" in result:
        ls = result["lsoda"]
        lines += [
            f"  solve_ivp LSODA (rtol {ls['rtol']:g}, atol {ls['atol']:g}, split at input "
            f"corners): {ls['wall_time_s']:.2f} s; its end position differs from ours by "
            f"{ls['pattern_difference_nm']:.3f} nm",
            f"  speed-up over LSODA: {result['speedup_over_lsoda']:.0f}x  [issue: >= 20x]",
            "accuracy against solve_ivp Radau (rtol 1e-10), table position:      ours      LSODA",
        ]
        lines += [
            f"  {a['case']:<36} {a['error_nm']:8.4f} nm {a['lsoda_error_nm']:8.4f} nm"
            f"   (X = {a['table_position_um']:.4f} um)"
            for a in result["accuracy_vs_radau"]
        ]
        lines.append(
            f"  worst error: ours {result['worst_error_nm']:.4f} nm, LSODA "
            f"{result['lsoda_worst_error_nm']:.4f} nm  [issue: <= 1 nm]"
        )
    return result, "\n".join(lines)


# --- control, limit, jog, commission (the controller in simulated time) --------------------
def _control_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--random-count", type=int, default=200, help="random moves (default 200)")
    p.add_argument(
        "--robust-count",
        type=int,
        default=50,
        help="random moves per robustness plant (default 50)",
    )


def _control(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.scenario.bench import format_table, run_bench

    in_range("--random-count", args.random_count, 1, 10_000)
    in_range("--robust-count", args.robust_count, 1, 10_000)
    result = run_bench(args.random_count, args.robust_count, progress=_say)
    return result, format_table(result)


def _limit_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plant", metavar="FILE", help="a plant file (default: the reference)")
    p.add_argument(
        "--profile",
        metavar="FILE",
        help="a stage profile: the bound on its model, the controller built on it",
    )
    p.add_argument("--random-count", type=int, default=200, help="random moves (default 200)")
    p.add_argument("--seed", type=int, default=1, help="the random moves' seed (default 1)")


def _limit(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.scenario.limit import format_table, run_limit

    in_range("--random-count", args.random_count, 1, 10_000)
    plant = load_plant(args.plant)
    model = load_profile_model(args.profile)
    result = run_limit(plant, model, args.random_count, args.seed, progress=_say)
    return result, format_table(result)


def _jog_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, default=8, help="noise seeds per speed (default 8)")


def _jog(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.scenario.jog import format_table, run_bench

    in_range("--seeds", args.seeds, 1, 100)
    result = run_bench(args.seeds)
    return result, format_table(result)


def _commission_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--count", type=int, default=50, help="random moves per plant (50)")
    p.add_argument("--seed", type=int, default=1, help="the moves' seed (default 1)")
    p.add_argument(
        "--plant",
        action="append",
        metavar="NAME",
        help="only this plant of the bench (repeatable; default: all nine)",
    )
    p.add_argument(
        "--family",
        type=int,
        metavar="N",
        help="N stages drawn at random (seeded by --seed) from labs' ranges instead of the "
        "nine plants: table 0.5-2 kg, 2.5-5 N/A, coil 2.5-6 ohm and 50-150 mH, friction 1-6 N "
        "(static 1.1-1.3 times), PZT stroke x0.3-2 and stiffness x0.2-2, breakaway 0.75-0.95, "
        "noise 0-2 nm; a stage whose coil cannot give 1.5 times its static friction is skipped",
    )


def _commission(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.scenario.commission import format_table, run_bench

    in_range("--count", args.count, 5, 1000)
    if args.family is not None:
        in_range("--family", args.family, 1, 1000, "stages")
    try:
        result = run_bench(
            args.count, args.seed, progress=_say, only=args.plant or None, family=args.family
        )
    except ValueError as exc:
        raise UsageError(f"--plant: {exc}") from None
    return result, format_table(result)


# --- the console and its parts, live --------------------------------------------------------
def _server_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clients", type=int, default=20, help="WebSocket clients (default 20)")
    p.add_argument("--seconds", type=float, default=60.0, help="run length (default 60)")
    p.add_argument("--axes", type=int, default=1, help="simulated axes in one console (default 1)")
    p.add_argument(
        "--idle-seconds", type=float, default=10.0, help="CPU measured idle first (default 10)"
    )


def _server(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.benchmarks.server import format_table, run_bench

    in_range("--clients", args.clients, 1, 200)
    in_range("--seconds", args.seconds, 5, 3600)
    in_range("--axes", args.axes, 1, 8)
    in_range("--idle-seconds", args.idle_seconds, 0, 600)
    result = run_bench(args.clients, args.seconds, idle_s=args.idle_seconds, axes=args.axes)
    return result, format_table(result)


def _console_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=30.0, help="run length (default 30)")
    p.add_argument("--no-scene", action="store_true", help="serve without the 3D scene")


def _console(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.benchmarks.console import format_table, run_bench

    in_range("--seconds", args.seconds, 5, 3600)
    try:
        result = run_bench(args.seconds, scene=not args.no_scene)
    except RuntimeError as exc:
        raise UsageError(str(exc)) from None
    return result, format_table(result)


def _device_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=60.0, help="lockstep run (default 60)")
    p.add_argument(
        "--latency-seconds", type=float, default=5.0, help="per round-trip run (default 5)"
    )


def _device(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.benchmarks.device import format_table, run_bench

    in_range("--seconds", args.seconds, 1, 3600)
    in_range("--latency-seconds", args.latency_seconds, 1, 3600)
    result = run_bench(args.seconds, args.latency_seconds)
    return result, format_table(result)


def _realtime_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=10.0, help="run length (default 10)")
    p.add_argument("--clients", type=int, default=20, help="WebSocket clients (default 20)")
    p.add_argument("--hogs", type=int, default=2, help="CPU hogs beside it (default 2)")
    p.add_argument(
        "--lockstep-moves",
        type=int,
        default=None,
        help="moves of the lockstep run beside it (default: as many as the realtime run)",
    )
    p.add_argument(
        "--axes", type=int, default=1, help="axes, each on an emulator of its own (default 1)"
    )
    p.add_argument(
        "--horizon-ms",
        type=int,
        default=None,
        help="each board's command horizon, ms (default: the link's, 100 over TCP; 200 where "
        "the loop did not get real-time priority)",
    )
    p.add_argument(
        "--url",
        help="drive this running console's first axis instead (the compose demo, say): the "
        "same moves, clients and hogs, no lockstep run and no stall",
    )
    p.add_argument("--token", help="with --url: the console's token")


def _realtime(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.benchmarks.realtime import format_table, run_against, run_bench

    in_range("--minutes", args.minutes, 0.1, 600)
    in_range("--hogs", args.hogs, 0, 64)
    in_range("--clients", args.clients, 0, 200)
    in_range("--axes", args.axes, 1, 8)
    _horizon(args.horizon_ms)
    if args.url is not None:
        result = run_against(args.url, args.minutes, args.clients, args.hogs, token(args.token))
    else:
        result = run_bench(
            args.minutes, args.clients, args.hogs, args.lockstep_moves, args.axes, args.horizon_ms
        )
    return result, format_table(result)


def _store_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--axes", type=int, default=3, help="axes writing at once (default 3)")
    p.add_argument(
        "--moves", type=int, default=100_000, help="finished moves in the index (default 100000)"
    )
    p.add_argument(
        "--telemetry-gb",
        type=float,
        default=1.0,
        help="GB of recorded telemetry generated for the queries and retention (default 1)",
    )


def _store(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.benchmarks.store import format_table, run_bench

    in_range("--axes", args.axes, 1, 8)
    in_range("--moves", args.moves, 1_000, 10_000_000)
    in_range("--telemetry-gb", args.telemetry_gb, 0.01, 100)
    result = run_bench(args.axes, args.moves, args.telemetry_gb)
    return result, format_table(result)


def _soak_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=10.0, help="run length (default 10)")
    p.add_argument("--clients", type=int, default=20, help="WebSocket clients (default 20)")


def _soak(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.benchmarks.soak import format_table, run_bench

    in_range("--minutes", args.minutes, 0.5, 1440)
    in_range("--clients", args.clients, 0, 200)
    result = run_bench(args.minutes, args.clients)
    return result, format_table(result)


def _ioc_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--moves", type=int, default=20, help="moves each way (default 20)")
    p.add_argument(
        "--seconds",
        type=float,
        default=66.0,
        help="each load phase (default 66: the loop's lag covers its last 65 s)",
    )
    p.add_argument("--clients", type=int, default=20, help="CA monitor clients (default 20)")


def _ioc(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.benchmarks.ioc import format_table, run_bench

    in_range("--moves", args.moves, 2, 1000)
    in_range("--seconds", args.seconds, 5, 3600)
    in_range("--clients", args.clients, 0, 200)
    result = run_bench(args.moves, args.seconds, args.clients)
    return result, format_table(result)


@dataclass(frozen=True)
class Benchmark:
    name: str
    help: str
    arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], tuple[dict[str, Any], str]]
    description: str | None = None


LIMIT_DESCRIPTION = (
    "The least time a move can take on the stage's model: the rough phase as a minimum-time "
    "problem on the 1 ms drive grid (drive voltage and amplifier current limits, coil "
    "inductance and resistance, back-EMF, damping, any friction between the Coulomb and the "
    "static; the table at rest within a PZT pulse's largest step of the target), plus the "
    "least time after one PZT pulse before the table is at rest. Printed per move beside the "
    "default controller's settle time on the stage, with the ratio."
)

BENCHMARKS = (
    Benchmark("sim", "simulator speed and accuracy against scipy", _sim_args, _sim),
    Benchmark("control", "every controller figure, beside the paper's", _control_args, _control),
    Benchmark(
        "limit",
        "the least time each move can take on the stage (a lower bound), beside the default "
        "controller's",
        _limit_args,
        _limit,
        LIMIT_DESCRIPTION,
    ),
    Benchmark(
        "jog", "continuous jogs: how straight at their speed, how far after a Stop", _jog_args, _jog
    ),
    Benchmark(
        "commission",
        "commissioning on plants unlike the reference, before and after",
        _commission_args,
        _commission,
    ),
    Benchmark("server", "the console under many WebSocket clients", _server_args, _server),
    Benchmark("console", "the browser console's plot rate and memory", _console_args, _console),
    Benchmark("device", "the device link: round trips, 1 kHz lockstep", _device_args, _device),
    Benchmark(
        "realtime",
        "a board on its own clock, a busy host: faults, settle, horizon, stall",
        _realtime_args,
        _realtime,
    ),
    Benchmark(
        "store",
        "the recorder's store: bytes per hour, write rate, query times, retention",
        _store_args,
        _store,
    ),
    Benchmark(
        "soak",
        "a long run with the recorder on: memory, the store's consistency, SIGKILL",
        _soak_args,
        _soak,
    ),
    Benchmark(
        "ioc",
        "the EPICS IOC beside REST: put to actuation and completion, .RBV rate, load",
        _ioc_args,
        _ioc,
    ),
)


def _runner(
    run: Callable[[argparse.Namespace], tuple[dict[str, Any], str]],
) -> Callable[[argparse.Namespace], int]:
    def go(args: argparse.Namespace) -> int:
        result, table = run(args)
        print_json_or_table(result, args.json, table)
        return 0

    return go


def _latency(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from backend.benchmarks.latency import format_table, run_latency

    in_range("--seconds", args.seconds, 2, 3600)
    result = run_latency(args.seconds)
    return result, format_table(result)


def register(sub: Any, parser_class: type[argparse.ArgumentParser]) -> None:
    bench = sub.add_parser("bench", help="measure the figures the issues ask for")
    bench_sub = bench.add_subparsers(dest="what", required=True, parser_class=parser_class)
    for b in BENCHMARKS:
        p = bench_sub.add_parser(b.name, help=b.help, description=b.description)
        add_json(p)
        b.arguments(p)
        p.set_defaults(run=_runner(b.run))

    lat = sub.add_parser(
        "latency", help="how late this host wakes a 1 kHz loop; can it drive a realtime board"
    )
    lat.add_argument("--seconds", type=float, default=20.0, help="run length (default 20)")
    add_json(lat)
    lat.set_defaults(run=_runner(_latency))
