"""Telemetry CSV and the figure of a scenario run, in the style of the paper's Fig. 10."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from backend.records import TELEMETRY, TELEMETRY_NAMES, Mode
from backend.scenario.runner import RunResult


def write_telemetry_csv(result: RunResult, path: Path) -> None:
    cols = result.telemetry.columns
    n = len(cols["t_s"])
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(TELEMETRY_NAMES)
        for k in range(n):
            w.writerow(
                [
                    Mode.from_code(int(cols["mode"][k])).value
                    if c.name == "mode"
                    else f"{cols[c.name][k]:.{c.decimals}f}"
                    for c in TELEMETRY
                ]
            )


def write_figure(result: RunResult, path: Path, title: str) -> None:
    """Displacement with a zoom on the last approach, VCM and PZT commands, U_eq and Delta U."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = result.telemetry.columns
    t = c["t_s"]
    fig, axes = plt.subplots(
        4, 1, figsize=(9, 10), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.5, 1.5]}
    )
    ax = axes[0]
    ax.plot(t, c["position_um"], lw=1.0, label="position (sensor)")
    ax.plot(t, c["target_um"], "k--", lw=0.8, label="target")
    ax.set_ylabel("displacement (um)")
    ax.set_title(title)
    ax.legend(loc="upper right")
    # Zoom on the final approach of the first move.
    move = result.moves[0]
    if move.settle_s is not None:
        t0 = t[0] + max(move.settle_s - 0.15, 0.0)
        sel = (t >= t0) & (t <= t0 + 0.3)
        inset = ax.inset_axes((0.2, 0.1, 0.3, 0.5))  # below the hold of the first move
        inset.step(t[sel], (c["position_um"][sel] - move.target_um) * 1e3, where="post", lw=0.8)
        inset.axhline(10, color="r", lw=0.5)
        inset.axhline(-10, color="r", lw=0.5)
        inset.set_ylim(-200, 200)
        inset.set_title("error near the target (nm)", fontsize=8)
        inset.tick_params(labelsize=7)
    axes[1].plot(t, c["vcm_voltage_v"], lw=0.8, label="VCM (V)")
    axes[1].set_ylabel("VCM voltage (V)")
    axes[2].plot(t, c["pzt_voltage_v"], lw=0.8, color="C3")
    axes[2].set_ylabel("PZT voltage (V)")
    axes[3].plot(t, c["u_eq_v"], lw=0.8, label="U_eq")
    axes[3].plot(t, c["delta_u_v"], lw=0.8, label="Delta U")
    axes[3].set_ylabel("IVSC (V)")
    axes[3].set_xlabel("time (s)")
    axes[3].legend(loc="upper right")
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary(values: list[float | None]) -> dict[str, float | None]:
    got = [v for v in values if v is not None]
    if not got:
        return {"median": None, "p95": None, "max": None}
    return {
        "median": float(np.median(got)),
        "p95": float(np.percentile(got, 95)),
        "max": float(np.max(got)),
    }
