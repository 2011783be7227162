"""The paper's VCM identification (Sec. VI.A) run on the simulated VCM alone, compared with the
plant's true values: the experiment of `piezo-console identify`. The estimator itself is
`backend.control.identification`; the bench is the simulator's, reached through its adapter.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from backend.control.identification import (
    BENCH_CURRENT_NOISE_A,
    DEFAULT_CUTOFF_HZ,
    DEFAULT_DT_S,
    DEFAULT_DURATION_S,
    PARAMETER_KEYS,
    IdentificationError,
    Multisine,
    estimate_vcm_parameters,
)
from backend.hardware.sim_stage import Plant, vcm_alone


def relative_errors(identified: dict[str, float], params: Plant) -> dict[str, float]:
    """|identified - true| / |true| per key."""
    return {
        key: abs(identified[key] - getattr(params, key)) / abs(getattr(params, key))
        for key in PARAMETER_KEYS
    }


def identify(
    params: Plant | None = None,
    seed: int = 0,
    *,
    duration_s: float = DEFAULT_DURATION_S,
    dt_s: float = DEFAULT_DT_S,
    current_noise_a: float | None = BENCH_CURRENT_NOISE_A,
    excitation: Multisine | None = None,
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
) -> dict[str, Any]:
    """Run the paper's identification on the simulated VCM alone and compare with the truth.

    `params` is the plant (default: the reference stage); its sensor_noise_m applies as it is.
    `current_noise_a` is the current monitor's noise for this run, on top of its 5 mA steps
    (default 2 mA, a realistic monitor; None keeps the plant's own current_noise_a, which is 0 on
    the reference stage). Deterministic for a given seed.

    Returns {"identified", "true", "relative_error"} keyed by the TOML names (relative_error is
    |identified - true| / |true|), and "run" with the settings and the peaks the run reached.
    Raises IdentificationError if the shaft left the sensor's range or the current reached the
    amplifier's limit (the excitation is too strong for that plant), ValueError on bad arguments.
    """
    plant = params if params is not None else Plant.reference()
    if current_noise_a is not None:
        plant = plant.replace(current_noise_a=current_noise_a)
    wave = excitation if excitation is not None else Multisine()
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    shortest = wave.ramp_s + 2.0 / min(wave.frequencies_hz)
    if not (math.isfinite(duration_s) and duration_s >= shortest):
        raise ValueError(
            f"duration_s must be at least {shortest:g} s (the fade-in and two "
            f"periods of the lowest frequency), got {duration_s!r}"
        )

    n = round(duration_s / dt_s)
    bench = vcm_alone(plant, seed, dt_s)
    record = bench.run(wave.voltage_v(np.arange(n) * dt_s))
    if record.out_of_range.any():
        first = float(record.time_s[np.argmax(record.out_of_range)])
        raise IdentificationError(
            f"the shaft left the position sensor's +/-{bench.sensor_half_range_m * 1e3:g} mm at "
            f"t = {first:.3f} s: reduce the excitation's low-frequency amplitudes"
        )
    if bench.current_limit_exceeded:
        raise IdentificationError(
            f"the coil current reached the amplifier's {plant.vcm_current_limit_a:g} A limit: "
            "reduce the excitation"
        )

    estimate = estimate_vcm_parameters(
        record.voltage_v, record.position_m, record.coil_current_a, dt_s, cutoff_hz=cutoff_hz
    )
    true = {key: float(getattr(plant, key)) for key in PARAMETER_KEYS}
    return {
        "identified": estimate.parameters,
        "true": true,
        "relative_error": relative_errors(estimate.parameters, plant),
        # How far each estimate still moved over the record's last quarter (its uncertainty).
        "spread": {
            key: float(np.std(h[-max(len(h) // 4, 1) :])) for key, h in estimate.history.items()
        },
        "run": {
            "duration_s": n * dt_s,
            "sample_period_s": dt_s,
            "samples": n,
            "seed": seed,
            "current_noise_a": plant.current_noise_a,
            "current_resolution_a": plant.current_resolution_a,
            "sensor_noise_m": plant.sensor_noise_m,
            "sensor_resolution_m": plant.sensor_resolution_m,
            "filter_cutoff_hz": cutoff_hz,
            "excitation_hz": list(wave.frequencies_hz),
            "peak_voltage_v": float(np.max(np.abs(record.voltage_v))),
            "peak_position_m": float(np.max(np.abs(record.position_m))),
            "peak_current_a": float(np.max(np.abs(record.coil_current_a))),
            "assumption": "force_constant_n_per_a = back_emf_constant_vs_per_m (paper Table 1)",
        },
    }
