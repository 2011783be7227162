"""Commissioning a simulated stage in simulated time: the VCM's identification on its bench (the
paper's experiment, `backend.scenario.identify`), then the experiments on the whole stage
(`backend.runtime.commission`), into a profile."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from backend.control import commissioning as cm
from backend.control.model import NominalModel
from backend.control.stage_profile import StageProfile, model_from_profile
from backend.hardware.sim_stage import Plant, SimulatedStage
from backend.runtime import commands as cmd
from backend.runtime.commission import Commissioning
from backend.scenario.bench import friction_scaled
from backend.scenario.identify import identify
from backend.scenario.runner import random_targets, run_moves

UNITS = {
    "shaft_mass_kg": "kg",
    "vcm_damping_ns_per_m": "N s/m",
    "coil_inductance_h": "H",
    "coil_resistance_ohm": "ohm",
    "force_constant_n_per_a": "N/A",
    "back_emf_constant_vs_per_m": "V s/m",
}
VCM_KEYS = (
    "shaft_mass_kg",
    "vcm_damping_ns_per_m",
    "force_constant_n_per_a",
    "back_emf_constant_vs_per_m",
)


def identify_vcm(plant: Plant, seed: int = 0) -> tuple[dict[str, cm.Measured], float]:
    """The paper's VCM identification on the plant's VCM alone; each value's uncertainty is the
    spread of its estimate over the last quarter of the record (how far it had settled). The
    coil's R and L are measured again on the assembled stage (its coil as it is, warm or not)."""
    result = identify(plant, seed)
    out = {
        key: cm.Measured(float(result["identified"][key]), result["spread"][key], UNITS[key])
        for key in VCM_KEYS
    }
    return out, float(result["run"]["duration_s"])


def commission_plant(
    plant: Plant | None = None,
    seed: int = 0,
    stage_name: str = "simulator, the reference plant",
    controller: str = "hybrid",
    progress: Callable[[str, dict[str, cm.Measured]], None] | None = None,
) -> StageProfile:
    """Commission a simulated stage of `plant` in simulated time: a profile."""
    params = plant or Plant.reference()
    vcm, bench_s = identify_vcm(params, seed)
    stage = SimulatedStage(params, seed=seed, initial_position_m=0.0)
    config = cmd.ServoConfig.for_sensor(params.sensor_min_m, params.sensor_max_m)
    run = Commissioning.lockstep(stage, config, progress=progress, vcm=vcm)
    profile = run.commission(stage_name, controller, NominalModel.reference())
    return dataclasses.replace(profile, stage_time_s=run.stage_time_s + bench_s)


def bench_plants() -> dict[str, Plant]:
    """Stages as real ones differ from the reference: friction, mass, motor, PZT, guide."""
    ref = Plant.reference()
    friction = friction_scaled
    return {
        "reference": ref,
        "friction x0.5": friction(0.5),
        "friction x2": friction(2.0),
        "table mass x1.7": ref.replace(table_mass_kg=ref.table_mass_kg * 1.7),
        "weak motor (3.0 N/A, 5.5 ohm)": ref.replace(
            force_constant_n_per_a=3.0, back_emf_constant_vs_per_m=3.0, coil_resistance_ohm=5.5
        ),
        "PZT stroke x0.4": ref.replace(pzt_stroke_m_per_v=ref.pzt_stroke_m_per_v * 0.4),
        "PZT stiffness x0.2": ref.replace(pzt_stiffness_n_per_m=ref.pzt_stiffness_n_per_m * 0.2),
        "breakaway ratio 0.7": ref.replace(breakaway_ratio=0.7),
        "coil resistance +30%": ref.replace(coil_resistance_ohm=ref.coil_resistance_ohm * 1.3),
    }


def _figures(moves: list[Any]) -> dict[str, Any]:
    settle = [m.settle_s for m in moves if m.settled and m.settle_s is not None]
    within = [s for s in settle if s <= 1.0]
    return {
        "moves": len(moves),
        "settled_within_1_s": len(within) / len(moves),
        "median_settle_s": float(np.median(settle)) if settle else None,
        "p95_settle_s": float(np.percentile(settle, 95)) if settle else None,
        "pulses_per_move": float(np.mean([m.pulses for m in moves])),
    }


def run_bench(
    count: int = 50,
    seed: int = 1,
    progress: Callable[[str], None] | None = None,
    only: list[str] | None = None,
) -> dict[str, Any]:
    """Each plant (or those named in `only`) commissioned (simulated time), then `count` seeded
    random moves with the reference model and with the commissioned one."""
    say = progress or (lambda _: None)
    targets = random_targets(count, seed)
    plants = bench_plants()
    unknown = sorted(set(only or ()) - set(plants))
    if unknown:
        raise ValueError(f"no bench plant {unknown[0]!r}; the plants: {', '.join(plants)}")
    out: dict[str, Any] = {}
    for name, plant in plants.items():
        if only and name not in only:
            continue
        say(f"{name}: commissioning")
        try:
            profile = commission_plant(plant, seed, stage_name=f"simulator, {name}")
        except cm.CommissioningError as exc:
            out[name] = {"error": str(exc)}
            continue
        model = model_from_profile(profile)
        say(f"{name}: {count} moves, reference model and commissioned")
        ref = run_moves("hybrid", targets, 1.5, params=plant, seed=seed, start_m=250e-6)
        com = run_moves(
            "hybrid", targets, 1.5, params=plant, seed=seed, start_m=250e-6, model=model
        )
        out[name] = {
            "reference": _figures(ref.moves),
            "commissioned": _figures(com.moves),
            "commissioning_stage_s": profile.stage_time_s,
            "model": profile.model,
            "validation": profile.validation,
            "profile": {k: m.value for k, m in profile.measured.items()},
        }
    return {"plants": out, "moves_per_plant": count, "seed": seed}


def format_table(r: dict[str, Any]) -> str:
    def fmt(x: float | None, scale: float = 1.0, digits: int = 3) -> str:
        return "-" if x is None else f"{x * scale:.{digits}f}"

    lines = [
        f"{r['moves_per_plant']} seeded random moves (20-480 um, seed {r['seed']}) per plant, "
        "to 10 nm, with the reference model and after commissioning:",
        f"  {'plant':<30} {'':<13} {'<=1 s':>7} {'p50 s':>7} {'p95 s':>7} {'pulses':>7}"
        f" {'stage s':>8}",
    ]
    for name, x in r["plants"].items():
        if "error" in x:
            lines.append(f"  {name:<30} commissioning failed: {x['error']}")
            continue
        for which in ("reference", "commissioned"):
            f = x[which]
            stage_s = f"{x['commissioning_stage_s']:8.1f}" if which == "commissioned" else ""
            lines.append(
                f"  {name if which == 'reference' else '':<30} {which:<13} "
                f"{100 * f['settled_within_1_s']:6.0f}% {fmt(f['median_settle_s']):>7} "
                f"{fmt(f['p95_settle_s']):>7} {f['pulses_per_move']:7.1f} {stage_s}"
            )
    return "\n".join(lines)
