"""`piezo-console`: the command line of the console (benchmarks, scenarios, server).

Bad arguments exit with status 2 and one line on stderr, before anything is written.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any, NoReturn


class _Parser(argparse.ArgumentParser):
    """argparse, but errors are one line: 'piezo-console: error: ...'."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"piezo-console: error: {message}\n")


def _print_json_or_table(result: dict[str, Any], as_json: bool, table: str) -> None:
    if as_json:
        print(json.dumps(result, indent=2, default=float))
    else:
        print(table)


def _bench_sim(args: argparse.Namespace) -> int:
    from sim.benchmark import run_benchmark

    result = run_benchmark(radau=not args.no_reference)
    lines = [
        f"pattern: {result['pattern']}",
        f"  simulated {result['sim_time_s']:.1f} s in {result['wall_time_s'] * 1e3:.1f} ms "
        f"(median of 5): {result['real_time_factor']:.0f}x real time  [issue: >= 100x]",
    ]
    if "lsoda" in result:
        ls = result["lsoda"]
        lines += [
            f"  solve_ivp LSODA (rtol {ls['rtol']:g}, split at pulse edges): "
            f"{ls['wall_time_s']:.2f} s, error {ls['error_vs_radau_nm']:.3f} nm vs Radau; "
            f"ours {result['pattern_error_vs_radau_nm']:.3f} nm",
            f"  speed-up over LSODA at the same accuracy: {result['speedup_over_lsoda']:.0f}x"
            "  [issue: >= 20x]",
            "accuracy against solve_ivp Radau (rtol 1e-10), table position:",
        ]
        lines += [f"  {a['case']:<36} {a['error_nm']:8.4f} nm   (X = {a['table_position_um']:.4f} um)"
                  for a in result["accuracy_vs_radau"]]
        lines.append(f"  worst error {result['worst_error_nm']:.4f} nm  [issue: <= 1 nm]")
    _print_json_or_table(result, args.json, "\n".join(lines))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="piezo-console", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    bench = sub.add_parser("bench", help="measure the figures the issues ask for")
    bench_sub = bench.add_subparsers(dest="what", required=True, parser_class=_Parser)
    b_sim = bench_sub.add_parser("sim", help="simulator speed and accuracy against scipy")
    b_sim.add_argument("--json", action="store_true", help="print one JSON object")
    b_sim.add_argument("--no-reference", action="store_true",
                       help="skip the scipy reference integrations (speed only)")
    b_sim.set_defaults(run=_bench_sim)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args))
    except KeyboardInterrupt:
        print("piezo-console: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
