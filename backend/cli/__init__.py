"""`piezo-console`: the command line of the console (benchmarks, scenarios, server).

Bad arguments exit with status 2 and one line on stderr, before anything is written.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from backend.cli import bench, commission, serve, tools
from backend.cli.common import Parser, UsageError


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="piezo-console", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    bench.register(sub, Parser)
    serve.register(sub)
    tools.register(sub)
    commission.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args))
    except UsageError as exc:
        print(f"piezo-console: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("piezo-console: interrupted", file=sys.stderr)
        return 130
