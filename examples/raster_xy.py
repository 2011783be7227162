"""XY raster: visit a grid with two axes moving together, and draw what was visited.

Each grid point is one coordinated move (`move_all`): both axes start at the same tick, and the
point counts when the last of them has settled to the tolerance. The report gives, per point,
the time to "all settled" (s, from the common start) and each axis's final error (nm); then
the median and worst. --plot writes a picture of the visited grid, each point coloured by its
settle time. The console needs two axes (a console.toml with [axes.x] and [axes.y]):

    .venv/bin/piezo-console serve --config console.toml
    .venv/bin/python examples/raster_xy.py --cols 10 --rows 5 --plot raster_xy.png
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from typing import Any

from backend.client import AuthError, ConflictError, ConsoleClient, ConsoleError


def grid_of(lo_um: float, hi_um: float, cols: int, rows: int) -> list[tuple[float, float]]:
    """A serpentine grid of cols x rows points, row by row (every other row backwards)."""
    if cols < 2 or rows < 2:
        raise SystemExit("raster_xy: --cols and --rows must be at least 2")

    def line(n: int) -> list[float]:
        return [round(lo_um + i * (hi_um - lo_um) / (n - 1), 6) for i in range(n)]

    xs = line(cols)
    out = []
    for row, y in enumerate(line(rows)):
        for x in xs if row % 2 == 0 else xs[::-1]:
            out.append((x, y))
    return out


def raster(
    console: ConsoleClient, axes: tuple[str, str], grid: list[tuple[float, float]], timeout_s: float
) -> dict[str, Any]:
    ax, ay = axes
    points = []
    for x, y in grid:
        try:
            record = console.move_all({ax: x, ay: y}, timeout_s=timeout_s)
            points.append(
                {
                    "x_um": x,
                    "y_um": y,
                    "settled": True,
                    "all_settled_s": record["all_settled_s"],
                    "start_spread_ms": record["start_spread_ms"],
                    "error_nm": {a: record["axes"][a]["metrics"]["final_error_nm"] for a in axes},
                    "error": None,
                }
            )
        except (ConflictError, AuthError):
            raise  # another client has control, or a token is missing: no move can run
        except ConsoleError as exc:  # a point refused or a move failed: report it, go on
            points.append({"x_um": x, "y_um": y, "settled": False, "error": str(exc)})
    settled = [p for p in points if p["settled"]]
    times = [p["all_settled_s"] for p in settled]
    summary = {
        "points": len(points),
        "settled": len(settled),
        "median_all_settled_s": statistics.median(times) if times else None,
        "worst_all_settled_s": max(times) if times else None,
        "worst_abs_error_nm": max(
            (abs(e) for p in settled for e in p["error_nm"].values()), default=None
        ),
        "worst_start_spread_ms": max((p["start_spread_ms"] for p in settled), default=None),
        "tolerance_nm": {a: console.axis(a).config()["tolerance_nm"] for a in axes},
    }
    return {"axes": list(axes), "summary": summary, "points": points}


def plot(result: dict[str, Any], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ax_name, ay_name = result["axes"]
    fig, ax = plt.subplots(figsize=(6.4, 5.6), dpi=120)
    pts = result["points"]
    ok = [p for p in pts if p["settled"]]
    bad = [p for p in pts if not p["settled"]]
    ax.plot([p["x_um"] for p in pts], [p["y_um"] for p in pts], color="0.8", lw=1, zorder=1)
    if ok:
        scatter = ax.scatter(
            [p["x_um"] for p in ok],
            [p["y_um"] for p in ok],
            c=[p["all_settled_s"] * 1e3 for p in ok],
            cmap="viridis",
            s=60,
            zorder=2,
        )
        fig.colorbar(scatter, ax=ax, label="time to all settled (ms)")
    if bad:
        ax.scatter(
            [p["x_um"] for p in bad],
            [p["y_um"] for p in bad],
            marker="x",
            color="red",
            s=80,
            label="not settled",
            zorder=3,
        )
        ax.legend(loc="upper right")
    s = result["summary"]
    ax.set_xlabel(f"{ax_name} (µm)")
    ax.set_ylabel(f"{ay_name} (µm)")
    title = f"XY raster: {s['settled']} of {s['points']} points settled"
    if s["settled"]:
        title += (
            f"\nall settled: median {s['median_all_settled_s'] * 1e3:.0f} ms, "
            f"worst {s['worst_all_settled_s'] * 1e3:.0f} ms"
        )
    ax.set_title(title)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def table(result: dict[str, Any]) -> str:
    ax_name, ay_name = result["axes"]
    lines = [
        f"{'#':>3} {ax_name + ' um':>9} {ay_name + ' um':>9} {'all settled s':>14} "
        f"{ax_name + ' err nm':>10} {ay_name + ' err nm':>10}"
    ]
    for i, p in enumerate(result["points"], 1):
        if p["error"]:
            lines.append(f"{i:>3} {p['x_um']:>9.3f} {p['y_um']:>9.3f}  failed: {p['error']}")
        else:
            e = p["error_nm"]
            lines.append(
                f"{i:>3} {p['x_um']:>9.3f} {p['y_um']:>9.3f} {p['all_settled_s']:>14.3f} "
                f"{e[ax_name]:>+10.1f} {e[ay_name]:>+10.1f}"
            )
    s = result["summary"]
    lines.append(f"settled {s['settled']} of {s['points']} points (every axis to its tolerance)")
    if s["settled"]:
        lines.append(
            f"time to all settled: median {s['median_all_settled_s']:.3f} s, worst "
            f"{s['worst_all_settled_s']:.3f} s; worst |error| {s['worst_abs_error_nm']:.1f} nm; "
            f"start spread at most {s['worst_start_spread_ms']:.3f} ms"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the console's address")
    parser.add_argument("--token", help="bearer token, if the console has one")
    parser.add_argument("--axes", default="x,y", help="the two axes, e.g. x,y (default)")
    parser.add_argument("--low", type=float, default=50.0, help="grid start on both axes, um")
    parser.add_argument("--high", type=float, default=450.0, help="grid end on both axes, um")
    parser.add_argument("--cols", type=int, default=5, help="points per row (x)")
    parser.add_argument("--rows", type=int, default=5, help="rows (y)")
    parser.add_argument("--timeout-s", type=float, default=10.0, help="per point, s")
    parser.add_argument("--plot", metavar="PNG", help="write a picture of the visited grid")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    names = tuple(a.strip() for a in args.axes.split(","))
    if len(names) != 2:
        raise SystemExit("raster_xy: --axes takes two axis names, e.g. x,y")
    grid = grid_of(args.low, args.high, args.cols, args.rows)
    try:
        with ConsoleClient(args.url, args.token, client_id="raster-xy") as console:
            known = [a["name"] for a in console.axes()]
            missing = [a for a in names if a not in known]
            if missing:
                print(
                    f"raster_xy: the console has no axis {missing[0]!r} (axes: "
                    f"{', '.join(known)}); serve it with a console.toml of two axes",
                    file=sys.stderr,
                )
                return 2
            result = raster(console, (names[0], names[1]), grid, args.timeout_s)
    except ConsoleError as exc:
        print(f"raster_xy: {exc}", file=sys.stderr)
        return 1
    if args.plot:
        plot(result, args.plot)
    print(json.dumps(result, indent=2) if args.json else table(result))
    return 0 if result["summary"]["settled"] == len(grid) else 1


if __name__ == "__main__":
    sys.exit(main())
