"""`piezo-console bench control`: every figure of the controller issue, measured in one run.

Reference plant, sensor noise on, fixed seeds. Robustness plants differ from the controller's
nominal model, which is never retuned.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from backend.hardware.sim_stage import Plant
from backend.runtime.metrics import MoveMetrics
from backend.scenario.runner import paper_targets, random_targets, run_moves, warm_up

PAPER_FORWARD_S, PAPER_BACKWARD_S = 1.28, 1.43


def friction_scaled(scale: float, plant: Plant | None = None) -> Plant:
    """The plant (the reference by default) with its dry friction, static and kinetic, scaled."""
    ref = plant or Plant.reference()
    return ref.replace(
        coulomb_friction_n=ref.coulomb_friction_n * scale,
        static_friction_n=ref.static_friction_n * scale,
    )


def robustness_plants() -> dict[str, Plant]:
    ref = Plant.reference()
    friction = friction_scaled

    return {
        "friction -30%": friction(0.7),
        "friction +30%": friction(1.3),
        "preload -30%": ref.replace(preload_n=7.0),
        "preload +30%": ref.replace(preload_n=13.0),
        "table mass -20%": ref.replace(table_mass_kg=0.881 * 0.8),
        "table mass +20%": ref.replace(table_mass_kg=0.881 * 1.2),
        "PZT stiffness x0.3": ref.replace(pzt_stiffness_n_per_m=1.5e7),
        "PZT stiffness x2": ref.replace(pzt_stiffness_n_per_m=1e8),
        "PZT edge 100 us": ref.replace(pzt_edge_s=100e-6),
        "coil resistance +15%": ref.replace(coil_resistance_ohm=3.657 * 1.15),
    }


def _rate(moves: list[MoveMetrics], within_s: float) -> float:
    return sum(m.settle_s is not None and m.settle_s <= within_s for m in moves) / len(moves)


def _median_settle(moves: list[MoveMetrics]) -> float | None:
    got = [m.settle_s for m in moves if m.settle_s is not None]
    return float(np.median(got)) if got else None


def run_bench(
    random_count: int = 200, robust_count: int = 50, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    say = progress or (lambda _: None)
    warm_up()
    out: dict[str, Any] = {}
    targets, windows = paper_targets()

    say("paper scenario, paper tuning")
    paper = run_moves("paper", targets, windows, seed=0)
    fwd, back = paper.moves
    out["paper_tuning"] = {
        "forward_settle_s": fwd.settle_s,
        "backward_settle_s": back.settle_s,
        "paper_forward_s": PAPER_FORWARD_S,
        "paper_backward_s": PAPER_BACKWARD_S,
        "forward_within_30pct": fwd.settle_s is not None
        and abs(fwd.settle_s - PAPER_FORWARD_S) <= 0.3 * PAPER_FORWARD_S,
        "backward_within_30pct": back.settle_s is not None
        and abs(back.settle_s - PAPER_BACKWARD_S) <= 0.3 * PAPER_BACKWARD_S,
        "forward_final_error_nm": fwd.final_error_nm,
        "backward_final_error_nm": back.final_error_nm,
        "forward_rough_s": fwd.rough_s,
        "backward_rough_s": back.rough_s,
    }

    say("paper scenario, hybrid tuning")
    runs = sorted(
        (run_moves("hybrid", targets, windows, seed=0) for _ in range(3)),
        key=lambda run: run.wall_time_s,
    )
    hybrid = runs[1]  # the median of three: the figures below are its
    fwd, back = hybrid.moves
    wall = hybrid.wall_time_s
    out["hybrid_paper"] = {
        "forward_settle_s": fwd.settle_s,
        "backward_settle_s": back.settle_s,
        "forward_final_error_nm": fwd.final_error_nm,
        "backward_final_error_nm": back.final_error_nm,
        "both_within_0_30_s": all(
            m.settle_s is not None and m.settle_s <= 0.30 for m in hybrid.moves
        ),
        # Holding: settle_s is the start of an unbroken run of readings within 10 nm that
        # lasts to the end of the 2.5 s window.
        "held_within_10_nm_s": [
            round(2.5 - m.settle_s, 3) if m.settle_s is not None else 0.0 for m in hybrid.moves
        ],
    }
    out["speed"] = {
        "sim_time_s": hybrid.sim_time_s,
        "wall_time_s": wall,
        "real_time_factor": hybrid.sim_time_s / wall,
        "servo_tick_us": _cost_us(hybrid.servo_ns),
        "stage_step_us": _cost_us(hybrid.stage_ns),
    }

    say(f"hybrid, {random_count} random moves, seed 1")
    rnd = run_moves("hybrid", random_targets(random_count, 1), 1.5, seed=1, start_m=250e-6)
    out["hybrid_random"] = {
        "moves": random_count,
        "settled_within_1_s": _rate(rnd.moves, 1.0),
        "median_settle_s": _median_settle(rnd.moves),
        "p95_settle_s": _p95(rnd.moves),
    }

    robust: dict[str, Any] = {}
    total, ok = 0, 0
    for name, plant in robustness_plants().items():
        say(f"robustness: {name}")
        started = time.perf_counter()
        run = run_moves(
            "hybrid", random_targets(robust_count, 2), 2.5, params=plant, seed=2, start_m=250e-6
        )
        rate = _rate(run.moves, 2.0)
        robust[name] = {
            "settled_within_2_s": rate,
            "median_settle_s": _median_settle(run.moves),
            "wall_s": time.perf_counter() - started,
        }
        total += len(run.moves)
        ok += round(rate * len(run.moves))
    out["robustness"] = {
        "plants": robust,
        "moves_per_plant": robust_count,
        "overall_settled_within_2_s": ok / total,
        "worst_plant_settled_within_2_s": min(r["settled_within_2_s"] for r in robust.values()),
    }

    say("pid baseline, 50 random moves")
    pid = run_moves("pid", random_targets(50, 1), 1.5, seed=1, start_m=250e-6)
    errors = sorted(abs(m.final_error_nm) for m in pid.moves)
    out["pid"] = {
        "moves": 50,
        "settled_within_10_nm": _rate(pid.moves, 1.5),
        "median_abs_final_error_nm": float(np.median(errors)),
        "max_abs_final_error_nm": float(errors[-1]),
    }
    return out


def _cost_us(ns: np.ndarray) -> dict[str, float]:
    return {
        "p50": float(np.percentile(ns, 50)) / 1e3,
        "p99": float(np.percentile(ns, 99)) / 1e3,
    }


def _p95(moves: list[MoveMetrics]) -> float | None:
    got = [m.settle_s for m in moves if m.settle_s is not None]
    return float(np.percentile(got, 95)) if got else None


def format_table(r: dict[str, Any]) -> str:
    def s(v: float | None) -> str:
        return f"{v:.3f} s" if v is not None else "never"

    p, h, rnd, rob, pid, sp = (
        r["paper_tuning"],
        r["hybrid_paper"],
        r["hybrid_random"],
        r["robustness"],
        r["pid"],
        r["speed"],
    )
    lines = [
        "paper scenario (450 um at 0 s, 200 um at 2.5 s)       forward      backward",
        f"  the paper (real device)                             {PAPER_FORWARD_S:.2f} s       "
        f"{PAPER_BACKWARD_S:.2f} s",
        f"  'paper' tuning, settle to 10 nm                     {s(p['forward_settle_s'])}"
        f"      {s(p['backward_settle_s'])}   [issue: within 30%]",
        f"  'hybrid' tuning, settle to 10 nm                    {s(h['forward_settle_s'])}"
        f"      {s(h['backward_settle_s'])}   [issue: <= 0.30 s]",
        f"  'hybrid' held within 10 nm after settling           {h['held_within_10_nm_s'][0]:.2f} s"
        f"       {h['held_within_10_nm_s'][1]:.2f} s   [issue: 2 s]",
        f"hybrid, {rnd['moves']} random moves (seed 1): {100 * rnd['settled_within_1_s']:.1f}% "
        f"settled within 1 s [>= 99%], median {s(rnd['median_settle_s'])} [<= 0.30 s], "
        f"p95 {s(rnd['p95_settle_s'])}",
        f"robustness, hybrid not retuned, {rob['moves_per_plant']} random moves per plant, "
        "settled within 2 s [>= 98%]:",
    ]
    for name, v in rob["plants"].items():
        lines.append(
            f"  {name:<22} {100 * v['settled_within_2_s']:6.1f}%   median {s(v['median_settle_s'])}"
        )
    lines += [
        f"  overall {100 * rob['overall_settled_within_2_s']:.1f}%, worst plant "
        f"{100 * rob['worst_plant_settled_within_2_s']:.1f}%",
        f"pid baseline (VCM only), 50 moves: {100 * pid['settled_within_10_nm']:.0f}% settled to "
        f"10 nm; median |final error| {pid['median_abs_final_error_nm']:.0f} nm, worst "
        f"{pid['max_abs_final_error_nm']:.0f} nm",
        f"speed: paper scenario, hybrid: {sp['real_time_factor']:.0f}x real time  [>= 60x]",
        f"  servo tick {sp['servo_tick_us']['p50']:.1f} us median [<= 12 us], "
        f"p99 {sp['servo_tick_us']['p99']:.1f} us; simulated stage's step "
        f"{sp['stage_step_us']['p50']:.1f} us median, p99 {sp['stage_step_us']['p99']:.1f} us",
    ]
    return "\n".join(lines)
