"""`piezo-console bench jog`: continuous jogs as an operator makes them (renewed every 0.2 s, as
the page does), in lockstep on the simulated stage with noise on: how straight the table runs at
the jog's speed, and how far it goes after a Stop."""

from __future__ import annotations

from typing import Any

import numpy as np

from backend.control.model import NominalModel
from backend.hardware.sim_stage import Plant, SimulatedStage
from backend.records import Mode
from backend.runtime import commands as cmd
from backend.runtime.servo import Servo
from backend.runtime.telemetry import TelemetryRing

SPEEDS_UM_S = (10.0, 50.0, 100.0, -50.0, 250.0)  # up to 100 um/s on the PZT, 250 on the VCM
JOG_TICKS = 800  # each jog 0.8 s, judged on its last 0.6 s
JUDGED_FROM = 200
AFTER_TICKS = 800  # and 0.8 s after its Stop


def jog_once(velocity_um_s: float, seed: int, plant: Plant | None = None) -> dict[str, Any]:
    """One jog from rest at 200 um (backward: from 300 um)."""
    params = plant or Plant.reference()
    start = 300e-6 if velocity_um_s < 0 else 200e-6
    stage = SimulatedStage(params, seed=seed, initial_position_m=start)
    config = cmd.ServoConfig.for_sensor(params.sensor_min_m, params.sensor_max_m)
    servo = Servo(stage, config, NominalModel.reference(), TelemetryRing(1 << 12))
    readings = stage.readings
    stage.collect()
    servo.observe(readings[0])

    def tick() -> float:
        servo.tick(readings[0])
        stage.advance()
        stage.collect()
        return servo.position_m

    for _ in range(100):
        tick()
    v = velocity_um_s * 1e-6
    positions = []
    for k in range(JOG_TICKS):
        if k % 200 == 0:
            servo.command(cmd.JogVelocity(v))
        positions.append(tick())
    t = np.arange(JOG_TICKS) * 1e-3
    tail = slice(JUDGED_FROM, None)
    speed, offset = np.polyfit(t[tail], positions[tail], 1)
    off_line = float(np.max(np.abs(np.polyval([speed, offset], t[tail]) - positions[tail])))
    at_stop = servo.position_m
    servo.command(cmd.Stop())
    after = np.array([tick() for _ in range(AFTER_TICKS)])
    return {
        "speed_um_s": float(speed) * 1e6,
        "off_line_um": off_line * 1e6,
        "after_stop_um": float(np.max(np.abs(after - at_stop))) * 1e6,
        "held_um": float(after[-1] - at_stop) * 1e6,
        "holding": servo.mode == Mode.HOLDING,
    }


def run_bench(seeds: int = 8) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for v in SPEEDS_UM_S:
        runs = [jog_once(v, seed) for seed in range(seeds)]
        out[f"{v:g}"] = {
            "speed_um_s": [min(r["speed_um_s"] for r in runs), max(r["speed_um_s"] for r in runs)],
            "worst_off_line_um": max(r["off_line_um"] for r in runs),
            "worst_after_stop_um": max(r["after_stop_um"] for r in runs),
            "holding_after_stop": sum(r["holding"] for r in runs),
        }
    return {"jogs": out, "seeds": seeds, "jog_s": JOG_TICKS * 1e-3}


def format_table(r: dict[str, Any]) -> str:
    lines = [
        f"continuous jogs, {r['seeds']} noise seeds each, {r['jog_s']:g} s (renewed every 0.2 s),"
        " then Stop; the reference plant:",
        f"  {'jog um/s':>9} {'speed um/s':>17} {'off line um':>12} {'after stop um':>14}"
        f" {'holding':>8}",
    ]
    for v, x in r["jogs"].items():
        lo, hi = x["speed_um_s"]
        lines.append(
            f"  {v:>9} {lo:8.1f}..{hi:<7.1f} {x['worst_off_line_um']:12.2f}"
            f" {x['worst_after_stop_um']:14.2f} {x['holding_after_stop']:>5}/{r['seeds']}"
        )
    return "\n".join(lines)
