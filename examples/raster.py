"""Raster: visit a grid of targets and report each move's settle time and final error.

The stage has one axis, so the raster is a line of targets visited in order, in as many passes
as asked (every other pass backwards, as a serpentine scan turns). Each move waits until the console
declares it settled; the report gives the settle time (s, from the command to the last entry
into the tolerance band), the final error (nm, reading minus target), the overshoot (um) and
the PZT pulses, then the median and worst figures. --json prints one JSON object instead.

    .venv/bin/python examples/raster.py --start 50 --stop 450 --step 50 --passes 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from typing import Any

from backend.client import AuthError, ConflictError, ConsoleClient, ConsoleError


def targets_of(start_um: float, stop_um: float, step_um: float, passes: int) -> list[float]:
    if step_um <= 0:
        raise SystemExit("raster: --step must be positive")
    count = round(abs(stop_um - start_um) / step_um) + 1
    direction = 1.0 if stop_um >= start_um else -1.0
    line = [round(start_um + direction * i * step_um, 6) for i in range(count)]
    out: list[float] = []
    for p in range(passes):
        this = line if p % 2 == 0 else line[::-1]
        out += this if p == 0 else this[1:]  # a turn does not revisit the end point
    return out


def raster(console: ConsoleClient, targets_um: list[float], timeout_s: float) -> dict[str, Any]:
    moves = []
    for target in targets_um:
        try:
            m = console.move(target_um=target, timeout_s=timeout_s)
            moves.append({**m, "target_um": target, "error": None})
        except (ConflictError, AuthError):
            raise  # another client has control, or a token is missing: no move can run
        except ConsoleError as exc:  # a target refused or a move failed: report it, go on
            moves.append({"target_um": target, "settled": False, "error": str(exc)})
    settled = [m for m in moves if m.get("settled")]
    summary = {
        "moves": len(moves),
        "settled": len(settled),
        "median_settle_s": statistics.median(m["settle_s"] for m in settled) if settled else None,
        "worst_settle_s": max(m["settle_s"] for m in settled) if settled else None,
        "worst_abs_error_nm": max(abs(m["final_error_nm"]) for m in settled) if settled else None,
        "tolerance_nm": console.config()["tolerance_nm"],
    }
    return {"summary": summary, "moves": moves}


def table(result: dict[str, Any]) -> str:
    lines = [
        f"{'#':>3} {'target um':>10} {'settle s':>9} {'error nm':>9} {'overshoot um':>13} "
        f"{'pulses':>6}"
    ]
    for i, m in enumerate(result["moves"], 1):
        if m.get("error"):
            lines.append(f"{i:>3} {m['target_um']:>10.3f}  refused or failed: {m['error']}")
        else:
            lines.append(
                f"{i:>3} {m['target_um']:>10.3f} {m['settle_s']:>9.3f} "
                f"{m['final_error_nm']:>+9.1f} {m['overshoot_um']:>13.3f} {m['pulses']:>6d}"
            )
    s = result["summary"]
    lines.append(f"settled {s['settled']} of {s['moves']} (tolerance {s['tolerance_nm']:g} nm)")
    if s["settled"]:
        lines.append(
            f"settle time: median {s['median_settle_s']:.3f} s, worst {s['worst_settle_s']:.3f} s;"
            f" worst |error| {s['worst_abs_error_nm']:.1f} nm"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the console's address")
    parser.add_argument("--token", help="bearer token, if the console has one")
    parser.add_argument("--start", type=float, default=50.0, help="first target, um")
    parser.add_argument("--stop", type=float, default=450.0, help="last target, um")
    parser.add_argument("--step", type=float, default=100.0, help="spacing, um")
    parser.add_argument("--passes", type=int, default=1, help="passes (serpentine)")
    parser.add_argument("--timeout-s", type=float, default=10.0, help="per move, s")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--takeover", action="store_true", help="take control from whoever holds it"
    )
    args = parser.parse_args()
    targets = targets_of(args.start, args.stop, args.step, args.passes)
    try:
        with ConsoleClient(args.url, args.token, client_id="raster") as console:
            if args.takeover:
                console.acquire(takeover=True)
            result = raster(console, targets, args.timeout_s)
    except ConsoleError as exc:
        print(f"raster: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(result, indent=2) if args.json else table(result))
    return 0 if result["summary"]["settled"] == len(targets) else 1


if __name__ == "__main__":
    sys.exit(main())
