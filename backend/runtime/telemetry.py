"""A ring of 1 kHz telemetry samples with sequence numbers: one writer (an axis's servo, in its
loop process), many readers (the WebSocket hub, the recorder, move metrics, the 3D scene).

The ring lives in a buffer it is given (shared memory between the loop process and the server)
or in one of its own. The writer fills a preallocated row and publishes it by bumping `next_seq`
last; a reader copies a range and then checks that the writer has not lapped it meanwhile, so
no lock is needed and the loop never waits for a reader. The columns are those of
`backend.records.TELEMETRY`; the mode is stored as its code.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from backend.records import TELEMETRY_NAMES

CAPACITY = 1 << 15  # 32.8 s at 1 kHz
NCOL = len(TELEMETRY_NAMES)
COLUMN = {name: i for i, name in enumerate(TELEMETRY_NAMES)}
_HEADER_BYTES = 64


def ring_bytes(capacity: int = CAPACITY) -> int:
    """The size of the buffer a ring of this capacity needs."""
    return _HEADER_BYTES + capacity * NCOL * 8


class TelemetryRing:
    def __init__(self, capacity: int = CAPACITY, buffer: Any = None) -> None:
        self.capacity = capacity
        if buffer is None:
            buffer = bytearray(ring_bytes(capacity))
        self._header = np.ndarray((8,), dtype=np.int64, buffer=buffer, offset=0)
        self._rows = np.ndarray((capacity, NCOL), dtype=np.float64, buffer=buffer, offset=64)

    @property
    def next_seq(self) -> int:
        """The sequence number the next sample will get."""
        return int(self._header[0])

    def append(
        self,
        t_s: float,
        target_um: float,
        position_um: float,
        true_position_um: float,
        vcm_voltage_v: float,
        pzt_voltage_v: float,
        coil_current_a: float,
        mode_code: int,
        u_eq_v: float,
        delta_u_v: float,
    ) -> None:
        """One sample, its values in the order of backend.records.TELEMETRY."""
        header = self._header
        seq = int(header[0])
        self._rows[seq % self.capacity] = (
            t_s,
            target_um,
            position_um,
            true_position_um,
            vcm_voltage_v,
            pzt_voltage_v,
            coil_current_a,
            mode_code,
            u_eq_v,
            delta_u_v,
        )
        header[0] = seq + 1

    def last(self, column: str) -> float:
        """The newest sample's value of a column (NaN before the first)."""
        seq = self.next_seq - 1
        if seq < 0:
            return float("nan")
        return float(self._rows[seq % self.capacity, COLUMN[column]])

    def read(self, start_seq: int, max_count: int = 1 << 14) -> tuple[int, dict[str, NDArray[Any]]]:
        """Samples from start_seq (or the oldest still held) up to now: (first_seq, columns).

        Columns are copies, with "seq" and "mode" (int codes) included.
        """
        end = self.next_seq
        first = max(start_seq, end - self.capacity + 1, 0)
        end = min(end, first + max_count)
        if end <= first:
            empty: dict[str, NDArray[Any]] = {f: np.zeros(0) for f in TELEMETRY_NAMES}
            empty["mode"] = np.zeros(0, dtype=np.int64)
            empty["seq"] = np.zeros(0, dtype=np.int64)
            return first, empty
        rows = self._rows[np.arange(first, end) % self.capacity]
        # The writer may have lapped the oldest rows while they were copied: drop those.
        lapped = self.next_seq - self.capacity + 1
        if lapped > first:
            rows = rows[np.arange(first, end) >= lapped]
            first = max(first, lapped)
        out: dict[str, NDArray[Any]] = {name: rows[:, i] for i, name in enumerate(TELEMETRY_NAMES)}
        out["mode"] = out["mode"].astype(np.int64)
        out["seq"] = np.arange(first, first + len(rows), dtype=np.int64)
        return first, out
