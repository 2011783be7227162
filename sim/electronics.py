"""The drive and sensing electronics of stage.md: DACs, amplifiers' ranges, sensor, current monitor.

Pure functions of numbers, so the simulator and the tests share one definition of each converter.
"""

from __future__ import annotations

import math


def dac_bipolar(volts: float, full_scale_v: float, bits: int) -> float:
    """A two's-complement DAC over +/-full_scale_v: the nearest code's voltage, saturated."""
    lsb = 2.0 * full_scale_v / (1 << bits)
    half = 1 << (bits - 1)
    code = min(max(round(volts / lsb), -half), half - 1)
    return code * lsb


def dac_unipolar(volts: float, full_scale_v: float, bits: int) -> float:
    """A straight-binary DAC over 0..full_scale_v: the nearest code's voltage, saturated."""
    lsb = full_scale_v / (1 << bits)
    code = min(max(round(volts / lsb), 0), (1 << bits) - 1)
    return code * lsb


def quantize(value: float, step: float) -> float:
    """Round to the nearest multiple of step, as an ADC with that resolution reports it."""
    return round(value / step) * step


def gap_sensor(
    position_m: float, noise_m: float, low_m: float, high_m: float, resolution_m: float
) -> tuple[float, bool]:
    """The capacitance sensor: noisy position, saturated at the range ends, then quantized.

    Returns (reading_m, out_of_range).
    """
    out_of_range = not (low_m <= position_m + noise_m <= high_m)
    clipped = min(max(position_m + noise_m, low_m), high_m)
    return quantize(clipped, resolution_m), out_of_range


def require_finite(name: str, value: float) -> float:
    """The value as a float, or a ValueError naming the argument."""
    if isinstance(value, (bool, str, bytes)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return number
