"""A ring buffer of 1 kHz samples with sequence numbers: one writer (the control loop), many
readers (the WebSocket publisher, the recorder, move metrics).

The writer fills preallocated arrays and publishes by bumping `next_seq` last; a reader copies a
range and then checks that the writer has not lapped it meanwhile, so no lock is needed and the
loop never waits for a reader.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

FIELDS = (
    "t_s",
    "position_um",
    "target_um",
    "true_position_um",
    "vcm_voltage_v",
    "pzt_voltage_v",
    "coil_current_a",
    "u_eq_v",
    "delta_u_v",
)
MODES = ("idle", "rough", "precision", "holding", "jogging", "stopping", "fault", "estop")
MODE_INDEX = {m: i for i, m in enumerate(MODES)}


class TelemetryRing:
    def __init__(self, capacity: int = 1 << 15) -> None:
        self.capacity = capacity
        self._data = {f: np.zeros(capacity) for f in FIELDS}
        self._mode = np.zeros(capacity, dtype=np.int8)
        self.next_seq = 0  # sequence number the next sample will get

    def append(
        self,
        t_s: float,
        position_um: float,
        target_um: float,
        true_position_um: float,
        vcm_voltage_v: float,
        pzt_voltage_v: float,
        coil_current_a: float,
        u_eq_v: float,
        delta_u_v: float,
        mode: int,
    ) -> None:
        i = self.next_seq % self.capacity
        d = self._data
        d["t_s"][i] = t_s
        d["position_um"][i] = position_um
        d["target_um"][i] = target_um
        d["true_position_um"][i] = true_position_um
        d["vcm_voltage_v"][i] = vcm_voltage_v
        d["pzt_voltage_v"][i] = pzt_voltage_v
        d["coil_current_a"][i] = coil_current_a
        d["u_eq_v"][i] = u_eq_v
        d["delta_u_v"][i] = delta_u_v
        self._mode[i] = mode
        self.next_seq += 1

    def read(self, start_seq: int, max_count: int = 1 << 14) -> tuple[int, dict[str, NDArray[Any]]]:
        """Samples from start_seq (or the oldest still held) up to now: (first_seq, columns).

        Columns are copies, with "seq" and "mode" (int) included.
        """
        end = self.next_seq
        first = max(start_seq, end - self.capacity + 1, 0)
        end = min(end, first + max_count)
        if end <= first:
            return first, {f: np.zeros(0) for f in (*FIELDS, "seq", "mode")}
        idx = np.arange(first, end) % self.capacity
        out: dict[str, NDArray[Any]] = {f: self._data[f][idx] for f in FIELDS}
        out["mode"] = self._mode[idx].astype(np.int64)
        # The writer may have lapped the oldest rows while they were copied: drop those.
        lapped = self.next_seq - self.capacity + 1
        if lapped > first:
            keep = np.arange(first, end) >= lapped
            out = {k: v[keep] for k, v in out.items()}
            first = max(first, lapped)
        out["seq"] = np.arange(first, first + len(out["t_s"]))
        return first, out
