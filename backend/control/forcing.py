"""Voltage forcing of the VCM coil: a lead that cancels the coil's L/R lag.

A voltage step reaches the coil current with the time constant L/R (26 ms on the reference stage).
Filtering the wanted steady voltage through (1 + s L/R) / (1 + s tau_f) makes the current follow
with tau_f instead: the drive overshoots briefly (up to its saturation) and then settles on the
steady value. With tau_f >= L/R it passes the voltage through unchanged.
"""

from __future__ import annotations

from typing import Any

SETTLED_V = 1e-6  # a filter this close to its steady voltage has settled (a DAC step is 0.3 mV)


class CoilForcing:
    __slots__ = ("_gain", "_rate", "_state")

    def __init__(
        self, coil_time_constant_s: float, forcing_time_constant_s: float, dt_s: float
    ) -> None:
        self._gain = max(coil_time_constant_s / forcing_time_constant_s, 1.0)
        self._rate = min(dt_s / forcing_time_constant_s, 1.0)
        self._state = 0.0

    def reset(self, steady_v: float) -> None:
        """Start from a coil already carrying the current of steady_v."""
        self._state = steady_v

    def update(self, steady_v: float) -> float:
        """One sample: the voltage to apply for a current that should reach steady_v / R."""
        out = self._state + self._gain * (steady_v - self._state)
        self._state += (steady_v - self._state) * self._rate
        return out

    def predict(self, out: Any, first: int, count: int, steady_v: float, limit_v: float) -> None:
        """out[first:count]: the voltages the next updates would give for a steady_v held, as
        the last update left the filter (its state is not changed)."""
        state, gain, rate = self._state, self._gain, self._rate
        for k in range(first, count):
            if abs(steady_v - state) < SETTLED_V:  # the rest of a long horizon: steady_v
                out[k:count] = min(max(steady_v, -limit_v), limit_v)
                return
            v = state + gain * (steady_v - state)
            out[k] = min(max(v, -limit_v), limit_v)
            state += (steady_v - state) * rate
