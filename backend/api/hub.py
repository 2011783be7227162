"""WebSocket telemetry: every 1 kHz sample to every client that keeps up, and no stale data to
one that does not.

A publisher thread takes new samples from the telemetry ring every 25 ms (40 messages a second),
encodes them once (the live columns of backend.records.TELEMETRY), and hands them to the event
loop, which only queues them for each client. Per client:

- A client that acknowledges what it read (it connects with `?ack=1` and sends `{"ack": seq}`
  when it wants more, as the page and the Python client do) has one message at a time on the
  way: the next goes when it acknowledges, and carries
  every sample that came meanwhile. However slowly it reads, what it gets is the newest the
  server had when it asked; a backlog beyond BOUND_S loses its oldest samples, counted in
  `"dropped": N` of the message that follows.
- A client that does not acknowledge (connected without ack=1, and has sent no ack) is sent messages
  as fast as its connection takes them, a backlog merged into one message; beyond BOUND_S the
  oldest samples go (counted in `"dropped"`). What its connection holds unread the server
  cannot count, so the keepalive measures it: a ping every PING_INTERVAL_S not answered within
  PING_TIMEOUT_S closes the socket (1011, "keepalive ping timeout"; the WebSocket settings in
  backend.cli), and a send that cannot go for BOUND_S closes it with 1008, saying so. It may
  still read what its own buffers hold: acknowledge to read only fresh data.

A fast client beside a slow one misses nothing; neither ever slows the control loop.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from backend.hardware.stage import TICK_S
from backend.records import LIVE_COLUMNS, TELEMETRY, Mode
from backend.runtime.telemetry import TelemetryRing

PERIOD_S = 0.025
BOUND_S = 2.0  # no reader is sent a backlog older than this
# The bound in samples, not messages: a publisher made late by a busy machine puts more than
# PERIOD_S of samples in a message (80 messages held 2,127 samples on CI).
BOUND_SAMPLES = round(BOUND_S / TICK_S)
PING_INTERVAL_S = 1.0
PING_TIMEOUT_S = BOUND_S
_DECIMALS = {c.name: c.decimals for c in TELEMETRY}
_MODE_NAMES = [Mode.from_code(code).value for code in range(len(Mode))]


@dataclass(frozen=True, slots=True)
class Message:
    """One publication: the JSON objects of its samples, comma-separated."""

    first_seq: int
    last_seq: int
    samples: int
    body: str


@dataclass(eq=False)
class Subscriber:
    """One client's stream of one axis (a client reading several axes has one per axis, all
    waking the same event)."""

    axis: str = "x"
    pending: deque[Message] = field(default_factory=deque)
    pending_samples: int = 0
    dropped: int = 0  # samples never sent to this client
    pending_dropped: int = 0  # of those, not yet reported to it
    sent: int = 0
    acking: bool = False  # it acknowledges (said so when it connected, or has acked)
    acked_seq: int | None = None
    in_flight: tuple[int, float] | None = None  # (last seq, when sent) awaiting its ack
    ack_lag_s: float = 0.0  # how long its newest acknowledgement took
    wake: asyncio.Event = field(default_factory=asyncio.Event)

    def put(self, message: Message) -> None:
        self.pending.append(message)
        self.pending_samples += message.samples
        while self.pending_samples > BOUND_SAMPLES and len(self.pending) > 1:
            old = self.pending.popleft()
            self.pending_samples -= old.samples
            self.dropped += old.samples
            self.pending_dropped += old.samples
        self.wake.set()

    @property
    def ready(self) -> bool:
        """Something to send, and (for a client that acknowledges) nothing unacknowledged."""
        return bool(self.pending) and not (self.in_flight is not None and self.acking)

    def take(self) -> str:
        """Everything pending as one message, with the count of samples left out before it."""
        messages = list(self.pending)
        self.pending.clear()
        self.pending_samples = 0
        head = f'{{"axis": "{self.axis}", '
        if self.pending_dropped:
            head += f'"dropped": {self.pending_dropped}, '
        self.pending_dropped = 0
        self.in_flight = (messages[-1].last_seq, time.monotonic())
        return head + '"samples": [' + ",".join(m.body for m in messages if m.body) + "]}"

    @property
    def in_flight_seq(self) -> int:
        """The last seq of the message on its way (-1: none)."""
        return self.in_flight[0] if self.in_flight is not None else -1

    def ack(self, seq: int) -> None:
        """The client has read up to seq and wants more."""
        self.acking = True
        if self.acked_seq is None or seq > self.acked_seq:
            self.acked_seq = seq
        if self.in_flight is not None and seq >= self.in_flight[0]:
            self.ack_lag_s = time.monotonic() - self.in_flight[1]
            self.in_flight = None
            self.wake.set()


class TelemetryHub:
    """The telemetry of every axis: one publisher thread reads each axis's ring."""

    def __init__(self, rings: Mapping[str, TelemetryRing]) -> None:
        self.rings = dict(rings)
        self.subscribers: set[Subscriber] = set()
        # Subscribers per axis: an axis nobody watches is skipped, not encoded (a thousand
        # samples a second each, the publisher's whole cost at rest).
        self._watchers = dict.fromkeys(self.rings, 0)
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

    def subscribe(
        self, axis: str, acking: bool = False, wake: asyncio.Event | None = None
    ) -> Subscriber:
        sub = Subscriber(axis=axis, acking=acking, wake=wake or asyncio.Event())
        self.subscribers.add(sub)
        self._watchers[axis] = self._watchers.get(axis, 0) + 1
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        if sub in self.subscribers:
            self.subscribers.discard(sub)
            self._watchers[sub.axis] -= 1

    def _run(self) -> None:
        next_seq = {axis: ring.next_seq for axis, ring in self.rings.items()}
        # On absolute deadlines: a wait of PERIOD_S after each pass ran slow by the pass's own
        # time (28 messages a second, not 40, on a busy machine). Deadlines missed are skipped,
        # not rushed: the next pass takes whatever samples came meanwhile.
        due = time.monotonic()
        while True:
            due += PERIOD_S
            now = time.monotonic()
            due = max(due, now)
            if self._stop.wait(due - now):
                return
            messages = []
            for axis, ring in self.rings.items():
                if not self._watchers.get(axis):
                    next_seq[axis] = ring.next_seq  # a subscriber starts from its arrival
                    continue
                _, cols = ring.read(next_seq[axis], 4096)
                n = len(cols["seq"])
                if n == 0:
                    continue
                next_seq[axis] = int(cols["seq"][-1]) + 1
                first = int(cols["seq"][0])
                messages.append((axis, Message(first, next_seq[axis] - 1, n, _encode(cols, n))))
            loop = self._loop
            if messages and loop is not None and not loop.is_closed():
                loop.call_soon_threadsafe(self._fan_out, messages)

    def _fan_out(self, messages: list[tuple[str, Message]]) -> None:
        self.messages += 1
        for axis, message in messages:
            for sub in self.subscribers:
                if sub.axis == axis:
                    sub.put(message)


def _encode(cols: Mapping[str, Any], n: int) -> str:
    """The samples as comma-separated JSON objects, each number rounded to its column's
    decimals (JSON has no NaN: a missing value is null). Column by column in numpy, then one
    json.dumps: sample by sample in Python it took 26 ms of CPU per 1,000 samples, 2.6 % of a
    core for each axis a page watches."""
    names = ("seq", *LIVE_COLUMNS)
    columns: list[list[Any]] = []
    for name in names:
        column = np.asarray(cols[name][:n])
        if name == "seq":
            columns.append(column.astype(np.int64).tolist())
        elif name == "mode":
            columns.append([_MODE_NAMES[int(code)] for code in column])
        else:
            values = np.round(column.astype(np.float64), _DECIMALS[name])
            finite = np.isfinite(values)
            listed = values.tolist()
            if not finite.all():
                listed = [v if ok else None for v, ok in zip(listed, finite.tolist(), strict=True)]
            columns.append(listed)
    samples = [dict(zip(names, row, strict=True)) for row in zip(*columns, strict=True)]
    return json.dumps(samples, allow_nan=False, separators=(",", ":"))[1:-1]
