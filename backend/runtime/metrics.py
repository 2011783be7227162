"""Per-move metrics of spec/metrics.md, from the 1 kHz samples of the quantized reading."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

ROUGH_BAND_M = 10e-6
MIN_TAIL_S = 0.2


@dataclass(frozen=True, slots=True)
class MoveMetrics:
    start_um: float
    target_um: float
    rough_s: float | None
    settle_s: float | None
    final_error_nm: float
    true_final_error_nm: float
    overshoot_um: float
    pulses: int
    settled: bool

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def move_metrics(
    t_s: NDArray[np.float64],
    target_m: float,
    start_m: float,
    reading_m: NDArray[np.float64],
    true_m: NDArray[np.float64],
    pulses: int,
    tol_m: float = 10e-9,
    timeout_s: float = 2.0,
) -> MoveMetrics:
    """Metrics of one move window; t_s[0] is the command instant."""
    t = t_s - t_s[0]
    error = target_m - reading_m
    inside = np.abs(error) < ROUGH_BAND_M
    rough_s = float(t[np.argmax(inside)]) if inside.any() else None
    # Tolerance compared in whole sensor counts, so float noise in the quantized reading
    # cannot turn a one-count error into a miss.
    ok = np.abs(error) <= tol_m * (1.0 + 1e-6)
    bad = np.flatnonzero(~ok)
    first = 0 if bad.size == 0 else int(bad[-1]) + 1
    settle_s: float | None = None
    if first < t.size and t[-1] - t[first] >= MIN_TAIL_S:
        settle_s = float(t[first])
    direction = 1.0 if target_m >= start_m else -1.0
    overshoot = max(0.0, float(np.max(direction * (reading_m - target_m))))
    return MoveMetrics(
        start_um=start_m * 1e6,
        target_um=target_m * 1e6,
        rough_s=rough_s,
        settle_s=settle_s,
        # The reading is on a 10 nm grid: to the picometre, without the float noise of
        # target - reading (one count read 10.000000000021927 nm).
        final_error_nm=round(float(error[-1]) * 1e9, 3),
        true_final_error_nm=float(target_m - true_m[-1]) * 1e9,
        overshoot_um=overshoot * 1e6,
        pulses=pulses,
        settled=settle_s is not None and settle_s <= timeout_s,
    )
