"""Plot a move: record one move, download its 1 kHz telemetry into numpy, plot it to a PNG.

The console records every motion; this script waits for the current recording to end (so the
move gets a run of its own), moves, waits for that run to close (one second after the stage
comes to rest), downloads its telemetry.csv as numpy arrays and plots position and target (um),
the error (nm, with the tolerance band) and both drives (V) against time.

    .venv/bin/python examples/plot_move.py --target 300 --out move.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from backend.client import ConsoleClient, ConsoleError


def record_move(console: ConsoleClient, target_um: float) -> tuple[dict, dict[str, np.ndarray]]:
    before = console.latest_run()
    metrics = console.move(target_um=target_um)
    run = console.latest_run()
    if run is None or (before is not None and run["run_id"] == before["run_id"]):
        raise ConsoleError("the move was not recorded as a run of its own")
    return metrics, console.run_telemetry(run["run_id"])


def plot(data: dict[str, np.ndarray], metrics: dict, tolerance_nm: float, out: Path) -> None:
    t = data["t_s"] - data["t_s"][0]
    error_nm = (data["position_um"] - data["target_um"]) * 1e3
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, sharex=True, figsize=(8, 7), layout="constrained")
    ax1.plot(t, data["target_um"], "k--", lw=1, label="target")
    ax1.plot(t, data["position_um"], lw=1.2, label="position (sensor)")
    ax1.set_ylabel("position (um)")
    ax1.legend(loc="lower right")
    ax1.set_title(
        f"move to {metrics['target_um']:.3f} um: settled in {metrics['settle_s']:.3f} s, "
        f"final error {metrics['final_error_nm']:+.0f} nm, {metrics['pulses']} PZT pulses"
    )
    ax2.plot(t, error_nm, lw=1)
    ax2.axhspan(-tolerance_nm, tolerance_nm, color="g", alpha=0.15, label="tolerance")
    ax2.set_ylim(-10 * tolerance_nm, 10 * tolerance_nm)
    ax2.set_ylabel("error (nm)")
    ax2.legend(loc="upper right")
    ax3.plot(t, data["vcm_voltage_v"], lw=1, label="VCM")
    ax3.plot(t, data["pzt_voltage_v"] / 10, lw=1, label="PZT / 10")
    ax3.set_ylabel("drive (V)")
    ax3.set_xlabel("time from the start of the run (s)")
    ax3.legend(loc="upper right")
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the console's address")
    parser.add_argument("--token", help="bearer token, if the console has one")
    parser.add_argument("--target", type=float, default=300.0, help="target, um")
    parser.add_argument("--out", type=Path, default=Path("move.png"), help="the PNG to write")
    parser.add_argument(
        "--takeover", action="store_true", help="take control from whoever holds it"
    )
    args = parser.parse_args()
    try:
        with ConsoleClient(args.url, args.token, client_id="plot-move") as console:
            if args.takeover:
                console.acquire(takeover=True)
            metrics, data = record_move(console, args.target)
            tolerance_nm = float(console.config()["tolerance_nm"])
    except ConsoleError as exc:
        print(f"plot_move: {exc}", file=sys.stderr)
        return 1
    plot(data, metrics, tolerance_nm, args.out)
    print(
        f"plot_move: {len(data['t_s'])} samples, settled in {metrics['settle_s']:.3f} s, "
        f"final error {metrics['final_error_nm']:+.1f} nm -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
