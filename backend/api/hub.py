"""WebSocket telemetry: every 1 kHz sample to every client that keeps up.

A publisher thread takes new samples from the telemetry ring every 25 ms (40 messages a second),
encodes them once, and hands the bytes to the event loop; the event loop only puts them into each
client's bounded queue. A client that falls behind loses its oldest messages (counted), never
slows the control loop or the other clients.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
from dataclasses import dataclass, field

from backend.records import Mode
from backend.runtime.telemetry import TelemetryRing

PERIOD_S = 0.025
QUEUE_MESSAGES = 200  # 5 s of telemetry per client


@dataclass(eq=False)
class Subscriber:
    queue: asyncio.Queue[str] = field(default_factory=lambda: asyncio.Queue(QUEUE_MESSAGES))
    dropped: int = 0
    sent: int = 0


class TelemetryHub:
    def __init__(self, ring: TelemetryRing) -> None:
        self.ring = ring
        self.subscribers: set[Subscriber] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="telemetry-publisher", daemon=True)
        self.messages = 0

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def subscribe(self) -> Subscriber:
        sub = Subscriber()
        self.subscribers.add(sub)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        self.subscribers.discard(sub)

    def _run(self) -> None:
        next_seq = self.ring.next_seq
        while not self._stop.wait(PERIOD_S):
            _, cols = self.ring.read(next_seq, 4096)
            n = len(cols["seq"])
            if n == 0:
                continue
            next_seq = int(cols["seq"][-1]) + 1
            samples = [
                {
                    "seq": int(s),
                    "t_s": round(float(t), 6),
                    "position_um": _finite(p),
                    "target_um": _finite(g),
                    "vcm_voltage_v": round(float(v), 5),
                    "pzt_voltage_v": round(float(z), 3),
                    "mode": Mode.from_code(int(m)).value,
                    "u_eq_v": round(float(ue), 4),
                    "delta_u_v": round(float(du), 4),
                }
                for s, t, p, g, v, z, m, ue, du in zip(
                    cols["seq"],
                    cols["t_s"],
                    cols["position_um"],
                    cols["target_um"],
                    cols["vcm_voltage_v"],
                    cols["pzt_voltage_v"],
                    cols["mode"],
                    cols["u_eq_v"],
                    cols["delta_u_v"],
                    strict=True,
                )
            ]
            payload = json.dumps({"samples": samples}, allow_nan=False, default=str)
            loop = self._loop
            if loop is not None and not loop.is_closed():
                loop.call_soon_threadsafe(self._fan_out, payload)

    def _fan_out(self, payload: str) -> None:
        self.messages += 1
        for sub in self.subscribers:
            q = sub.queue
            if q.full():
                q.get_nowait()
                sub.dropped += 1
            q.put_nowait(payload)


def _finite(value: float) -> float | None:
    """JSON has no NaN: a missing reading is null."""
    v = float(value)
    return v if math.isfinite(v) else None
