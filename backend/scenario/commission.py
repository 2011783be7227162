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


# The ranges a family of stages is drawn from (uniformly), as labs' stages differ from the
# reference: another table, coil, stack and guide. The PZT's stroke and stiffness are factors
# of the reference's. Above about 2.5 nm rms, sensor noise alone pushes 10 nm readings out of
# tolerance within a window, so the family stops at 2 nm.
FAMILY_RANGES: dict[str, tuple[float, float]] = {
    "table_mass_kg": (0.5, 2.0),
    "force_constant_n_per_a": (2.5, 5.0),  # the back-EMF constant equal to it
    "coil_resistance_ohm": (2.5, 6.0),
    "coil_inductance_h": (0.050, 0.150),
    "coulomb_friction_n": (1.0, 6.0),
    "static_over_coulomb": (1.1, 1.3),
    "pzt_stroke_factor": (0.3, 2.0),
    "pzt_stiffness_factor": (0.2, 2.0),
    "breakaway_ratio": (0.75, 0.95),
    "sensor_noise_m": (0.0, 2e-9),
}
# A stage whose coil cannot push this many times its static friction at the drive limit is one
# no controller of this kind drives: the family skips it (and says how many it skipped).
THRUST_MARGIN = 1.5


def drive_limit_thrust_n(plant: Plant) -> float:
    """The coil's steady thrust at the drive limit: the amplifier's full voltage over the coil's
    resistance, or its current limit if lower, times the force constant."""
    volts = plant.vcm_dac_range_v * plant.vcm_amplifier_gain
    amps = min(volts / plant.coil_resistance_ohm, plant.vcm_current_limit_a)
    return plant.force_constant_n_per_a * amps


def static_friction_n(plant: Plant) -> float:
    """The stage's static friction: the plant's, at the reference normal load, scaled by the
    table's weight (and preload)."""
    return plant.static_friction_n * plant.friction_scale


def family_plants(n: int, seed: int) -> tuple[dict[str, Plant], int]:
    """n stages drawn at random from FAMILY_RANGES (seeded), and how many draws were skipped
    because their coil could not give THRUST_MARGIN times their static friction."""
    ref = Plant.reference()
    rng = np.random.default_rng(seed)
    plants: dict[str, Plant] = {}
    skipped = 0
    while len(plants) < n:
        d = {key: float(rng.uniform(lo, hi)) for key, (lo, hi) in FAMILY_RANGES.items()}
        # The friction drawn is the stage's own; the plant's friction parameters are at the
        # reference normal load, and scale with the table's weight.
        heavy = ref.replace(table_mass_kg=d["table_mass_kg"])
        coulomb = d["coulomb_friction_n"] / heavy.friction_scale
        plant = ref.replace(
            table_mass_kg=d["table_mass_kg"],
            bristle_damping_ns_per_m=float(
                np.sqrt(ref.bristle_stiffness_n_per_m * (ref.shaft_mass_kg + d["table_mass_kg"]))
            ),
            force_constant_n_per_a=d["force_constant_n_per_a"],
            back_emf_constant_vs_per_m=d["force_constant_n_per_a"],
            coil_resistance_ohm=d["coil_resistance_ohm"],
            coil_inductance_h=d["coil_inductance_h"],
            coulomb_friction_n=coulomb,
            static_friction_n=coulomb * d["static_over_coulomb"],
            pzt_stroke_m_per_v=ref.pzt_stroke_m_per_v * d["pzt_stroke_factor"],
            pzt_stiffness_n_per_m=ref.pzt_stiffness_n_per_m * d["pzt_stiffness_factor"],
            breakaway_ratio=d["breakaway_ratio"],
            sensor_noise_m=d["sensor_noise_m"],
        )
        if drive_limit_thrust_n(plant) < THRUST_MARGIN * static_friction_n(plant):
            skipped += 1
            continue
        plants[f"stage {len(plants) + 1}"] = plant
    return plants, skipped


def family_row(plant: Plant) -> dict[str, float]:
    """What distinguishes a family's stage, in the units its table prints."""
    ref = Plant.reference()
    return {
        "table_mass_kg": round(plant.table_mass_kg, 3),
        "force_constant_n_per_a": round(plant.force_constant_n_per_a, 3),
        "coil_resistance_ohm": round(plant.coil_resistance_ohm, 3),
        "coil_inductance_mh": round(plant.coil_inductance_h * 1e3, 1),
        "coulomb_friction_n": round(plant.coulomb_friction_n * plant.friction_scale, 2),
        "static_friction_n": round(static_friction_n(plant), 2),
        "pzt_stroke_x": round(plant.pzt_stroke_m_per_v / ref.pzt_stroke_m_per_v, 2),
        "pzt_stiffness_x": round(plant.pzt_stiffness_n_per_m / ref.pzt_stiffness_n_per_m, 2),
        "breakaway_ratio": round(plant.breakaway_ratio, 3),
        "sensor_noise_nm": round(plant.sensor_noise_m * 1e9, 2),
        "thrust_at_limit_n": round(drive_limit_thrust_n(plant), 2),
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
    family: int | None = None,
) -> dict[str, Any]:
    """Each plant (or those named in `only`) commissioned (simulated time), then `count` seeded
    random moves with the reference model and with the commissioned one. With `family`, that
    many stages drawn at random (seeded by `seed`) instead of the nine named plants."""
    say = progress or (lambda _: None)
    targets = random_targets(count, seed)
    skipped = 0
    if family is not None:
        plants, skipped = family_plants(family, seed)
    else:
        plants = bench_plants()
    unknown = sorted(set(only or ()) - set(plants))
    if unknown:
        raise ValueError(f"no bench plant {unknown[0]!r}; the plants: {', '.join(plants)}")
    out: dict[str, Any] = {}
    for name, plant in plants.items():
        if only and name not in only:
            continue
        row = {"stage": family_row(plant)} if family is not None else {}
        say(f"{name}: {count} moves with the reference model")
        ref = run_moves("hybrid", targets, 1.5, params=plant, seed=seed, start_m=250e-6)
        say(f"{name}: commissioning")
        try:
            profile = commission_plant(plant, seed, stage_name=f"simulator, {name}")
        except cm.CommissioningError as exc:
            out[name] = {**row, "reference": _figures(ref.moves), "error": str(exc)}
            continue
        model = model_from_profile(profile)
        say(f"{name}: {count} moves, commissioned")
        com = run_moves(
            "hybrid", targets, 1.5, params=plant, seed=seed, start_m=250e-6, model=model
        )
        out[name] = {
            **row,
            "reference": _figures(ref.moves),
            "commissioned": _figures(com.moves),
            "commissioning_stage_s": profile.stage_time_s,
            "model": profile.model,
            "validation": profile.validation,
            "profile": {k: m.value for k, m in profile.measured.items()},
        }
    result: dict[str, Any] = {"plants": out, "moves_per_plant": count, "seed": seed}
    if family is not None:
        result["family"] = {"stages": family, "skipped": skipped, "summary": _summary(out)}
    return result


def _summary(plants: dict[str, Any]) -> dict[str, Any]:
    """A family's figures in one: how many commissioned, and all their moves together."""
    done = [x for x in plants.values() if "error" not in x]
    moves = sum(x["commissioned"]["moves"] for x in done)
    within = sum(x["commissioned"]["settled_within_1_s"] * x["commissioned"]["moves"] for x in done)
    medians = [x["commissioned"]["median_settle_s"] for x in done]
    worse = [
        name
        for name, x in plants.items()
        if "error" not in x
        and x["commissioned"]["settled_within_1_s"] < x["reference"]["settled_within_1_s"]
    ]
    return {
        "commissioned": len(done),
        "refused": len(plants) - len(done),
        "settled_within_1_s": within / moves if moves else None,
        "worst_median_s": None if None in medians or not medians else max(medians),
        "fewer_settled_than_nominal": worse,
    }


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
        if "stage" in x:
            st = x["stage"]
            lines.append(
                f"  {name}: {st['table_mass_kg']} kg, {st['force_constant_n_per_a']} N/A, "
                f"{st['coil_resistance_ohm']} ohm, {st['coil_inductance_mh']} mH, friction "
                f"{st['coulomb_friction_n']}/{st['static_friction_n']} N (thrust at the drive "
                f"limit {st['thrust_at_limit_n']} N), PZT stroke x{st['pzt_stroke_x']} "
                f"stiffness x{st['pzt_stiffness_x']}, breakaway {st['breakaway_ratio']}, "
                f"noise {st['sensor_noise_nm']} nm"
            )
        if "error" in x:
            f = x["reference"]
            lines.append(
                f"  {'':<30} {'reference':<13} {100 * f['settled_within_1_s']:6.0f}% "
                f"{fmt(f['median_settle_s']):>7} {fmt(f['p95_settle_s']):>7}"
            )
            lines.append(f"  {'':<30} refused: {x['error']}")
            continue
        for which in ("reference", "commissioned"):
            f = x[which]
            stage_s = f"{x['commissioning_stage_s']:8.1f}" if which == "commissioned" else ""
            lines.append(
                f"  {name if which == 'reference' else '':<30} {which:<13} "
                f"{100 * f['settled_within_1_s']:6.0f}% {fmt(f['median_settle_s']):>7} "
                f"{fmt(f['p95_settle_s']):>7} {f['pulses_per_move']:7.1f} {stage_s}"
            )
    fam = r.get("family")
    if fam is not None:
        s = fam["summary"]
        share = s["settled_within_1_s"]
        lines.append(
            f"family of {fam['stages']} (seed {r['seed']}; {fam['skipped']} draws skipped: "
            f"their coil gives under {THRUST_MARGIN} times their static friction): "
            f"{s['commissioned']} commissioned, {s['refused']} refused; after commissioning "
            f"{fmt(share, 100, 1)}% of their moves within 1 s, worst median "
            f"{fmt(s['worst_median_s'])} s; fewer settled than nominal: "
            f"{', '.join(s['fewer_settled_than_nominal']) or 'none'}"
        )
    return "\n".join(lines)
