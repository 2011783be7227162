"""The memory an axis's loop process shares with the server: a file in /dev/shm, mapped by both.

It holds the telemetry ring, the axis's state (numbers under a sequence lock, and the fault's
text), the history of the loop's lateness, and two doorbells the server rings for Stop and
E-STOP, which the loop reads at every tick without any lock, pipe or parsing in the way.

One writer per part: the loop writes the state, the lags and the ring; the server writes the
doorbells. A reader of the state retries while the version is odd or changed under it.
"""

from __future__ import annotations

import contextlib
import enum
import mmap
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.records import Mode
from backend.runtime.telemetry import CAPACITY, TelemetryRing, ring_bytes

LAG_HISTORY = 1 << 16
TEXT_BYTES = 1024
_SHM_DIR = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()


READ_PATIENCE_S = 0.05  # a reader waits this long for the loop to finish a write


class S(enum.IntEnum):
    """The slots of the state block (float64 each)."""

    VERSION = 0
    MODE = 1
    POSITION_M = 2
    TARGET_M = 3
    CURRENT_A = 4
    VCM_V = 5
    PZT_V = 6
    TIME_S = 7
    PULSES = 8
    IN_POSITION = 9
    FAULTS = 10
    LAG_S = 11
    OVERRUNS = 12
    ITERATIONS = 13
    HEARTBEAT = 14  # time.monotonic() of the loop's last iteration
    ESTOP_SEEN = 15
    STOP_SEEN = 16
    TEXT_LEN = 17
    LAG_COUNT = 18
    PID = 19
    TICKS = 20
    MAX_BATCH = 21  # the most readings one exchange brought (1: never late)
    LATE_EXCHANGES = 22  # exchanges that brought more than one reading
    PULSES_DROPPED = 23
    HORIZON_TICKS = 24
    HORIZON_DEEPEST = 25  # the deepest plan index a board has played
    READY = 26
    VELOCITY_M_S = 27


N_SLOTS = 32
# Plain ints for the loop's writes each tick: indexing numpy with an IntEnum member goes through
# its __index__ (about 0.5 us a time, 30 a tick).
_VERSION, _LAG_COUNT, _HEARTBEAT = int(S.VERSION), int(S.LAG_COUNT), int(S.HEARTBEAT)
_BELLS = 4  # estop requests, stop requests


@dataclass(frozen=True, slots=True)
class StateView:
    """One consistent copy of an axis's state, as the loop last wrote it."""

    mode: Mode
    position_m: float
    target_m: float
    current_a: float
    vcm_voltage_v: float
    pzt_voltage_v: float
    time_s: float
    pulses: int
    in_position: bool
    faults: int
    fault: str | None
    lag_s: float
    overruns: int
    iterations: int
    heartbeat: float
    estop_seen: int
    stop_seen: int
    ticks: int
    max_batch: int
    late_exchanges: int
    pulses_dropped: int
    horizon_ticks: int
    horizon_deepest: int
    ready: bool
    velocity_m_s: float
    seq: int


def shared_bytes(capacity: int = CAPACITY) -> int:
    return 8 * (N_SLOTS + _BELLS + LAG_HISTORY) + TEXT_BYTES + ring_bytes(capacity)


def _sweep() -> None:
    """Remove what servers that were killed left behind (their pid is in the name)."""
    for path in Path(_SHM_DIR).glob("piezo-axis-*"):
        pid = path.name.split("-")[2]
        if pid.isdigit() and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                path.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class AxisShared:
    """The mapping. `create()` in the server; `attach(path)` in the loop process."""

    def __init__(self, path: str, mm: mmap.mmap, owner: bool, capacity: int) -> None:
        self.path = path
        self._mm = mm
        self._owner = owner
        buf = memoryview(mm)
        off = 0
        self._state = np.ndarray((N_SLOTS,), dtype=np.float64, buffer=buf, offset=off)
        off += 8 * N_SLOTS
        self._bells = np.ndarray((_BELLS,), dtype=np.int64, buffer=buf, offset=off)
        off += 8 * _BELLS
        self._lags = np.ndarray((LAG_HISTORY,), dtype=np.float64, buffer=buf, offset=off)
        off += 8 * LAG_HISTORY
        self._text = np.ndarray((TEXT_BYTES,), dtype=np.uint8, buffer=buf, offset=off)
        self._last: tuple[np.ndarray, str | None] | None = None  # the last consistent read
        off += TEXT_BYTES
        self.ring = TelemetryRing(capacity, buf[off : off + ring_bytes(capacity)])
        self._buf = buf

    @classmethod
    def create(cls, axis: str, capacity: int = CAPACITY) -> AxisShared:
        _sweep()
        fd, path = tempfile.mkstemp(prefix=f"piezo-axis-{os.getpid()}-{axis}-", dir=_SHM_DIR)
        size = shared_bytes(capacity)
        try:
            os.ftruncate(fd, size)
            mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        return cls(path, mm, True, capacity)

    @classmethod
    def attach(cls, path: str, capacity: int = CAPACITY) -> AxisShared:
        fd = os.open(path, os.O_RDWR)
        try:
            mm = mmap.mmap(fd, shared_bytes(capacity))
        finally:
            os.close(fd)
        return cls(path, mm, False, capacity)

    def close(self) -> None:
        """Remove the file (in the server). The mapping itself stays until the last view of it
        is gone: a reader that still holds the ring reads valid, final data, never unmapped
        memory."""
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)

    # --- doorbells (server writes, loop reads) -----------------------------------------------
    def ring_estop(self) -> int:
        self._bells[0] += 1
        return int(self._bells[0])

    def ring_stop(self) -> int:
        self._bells[1] += 1
        return int(self._bells[1])

    @property
    def estop_rung(self) -> int:
        return int(self._bells[0])

    @property
    def stop_rung(self) -> int:
        return int(self._bells[1])

    # --- the state (loop writes) ---------------------------------------------------------------
    def begin_write(self) -> np.ndarray:
        s = self._state
        # Odd while a write is under way, whatever the last writer left: a loop killed in the
        # middle of one left it odd, and counting on from there made its replacement's writes
        # even (read as consistent half-written: mode fault, no fault text) and its rest odd
        # (every read waited out READ_PATIENCE_S for the copy before).
        version = float(s[_VERSION])
        s[_VERSION] = 2.0 * (version // 2.0) + 1.0
        return s

    def end_write(self) -> None:
        s = self._state
        s[_VERSION] = float(s[_VERSION]) + 1.0

    def write_text(self, text: str | None) -> None:
        """The fault's text (between begin_write and end_write)."""
        if text is None:
            self._state[S.TEXT_LEN] = -1.0
            return
        data = text.encode()[:TEXT_BYTES]
        self._text[: len(data)] = np.frombuffer(data, dtype=np.uint8)
        self._state[S.TEXT_LEN] = len(data)

    def add_lag(self, lag_s: float) -> None:
        n = int(self._state[_LAG_COUNT])
        self._lags[n % LAG_HISTORY] = lag_s
        self._state[_LAG_COUNT] = n + 1

    def set_heartbeat(self, now_mono: float) -> None:
        """The loop is alive (written between snapshots, while it waits on a board)."""
        self._state[_HEARTBEAT] = now_mono

    def clear_heartbeat(self) -> None:
        """The server, while no loop runs: forget the last one's heartbeat."""
        self._state[S.HEARTBEAT] = 0.0

    # --- readers -------------------------------------------------------------------------------
    def heartbeat(self) -> float:
        return float(self._state[S.HEARTBEAT])

    def slot(self, slot: S) -> float:
        return float(self._state[slot])

    def lags(self) -> np.ndarray:
        n = int(self._state[S.LAG_COUNT])
        return self._lags[: min(n, LAG_HISTORY)].copy()

    def read(self) -> StateView:
        """A consistent copy of the state. The loop holds a write for microseconds, but it can
        be stopped or preempted in the middle of one (SIGSTOP, a busy host): then the reader
        waits up to READ_PATIENCE_S, sleeping, and else answers with the last consistent copy
        (a stuck loop is the supervisor's to report; a state request must still answer; 1000
        bare retries used to run out in microseconds and answer 500)."""
        deadline = None
        while True:
            v0 = self._state[S.VERSION]
            if not int(v0) % 2:
                s = self._state.copy()
                n = int(s[S.TEXT_LEN])
                text = bytes(self._text[:n]).decode(errors="replace") if n >= 0 else None
                if self._state[S.VERSION] == v0:
                    self._last = (s, text)
                    break
            now = time.monotonic()
            if deadline is None:
                deadline = now + READ_PATIENCE_S
            elif now > deadline:
                if self._last is not None:
                    s, text = self._last
                else:
                    s = self._state.copy()
                    n = int(s[S.TEXT_LEN])
                    text = bytes(self._text[:n]).decode(errors="replace") if n >= 0 else None
                break
            time.sleep(0.0002)
        return StateView(
            mode=Mode.from_code(int(s[S.MODE])),
            position_m=float(s[S.POSITION_M]),
            target_m=float(s[S.TARGET_M]),
            current_a=float(s[S.CURRENT_A]),
            vcm_voltage_v=float(s[S.VCM_V]),
            pzt_voltage_v=float(s[S.PZT_V]),
            time_s=float(s[S.TIME_S]),
            pulses=int(s[S.PULSES]),
            in_position=bool(s[S.IN_POSITION]),
            faults=int(s[S.FAULTS]),
            fault=text,
            lag_s=float(s[S.LAG_S]),
            overruns=int(s[S.OVERRUNS]),
            iterations=int(s[S.ITERATIONS]),
            heartbeat=float(s[S.HEARTBEAT]),
            estop_seen=int(s[S.ESTOP_SEEN]),
            stop_seen=int(s[S.STOP_SEEN]),
            ticks=int(s[S.TICKS]),
            max_batch=int(s[S.MAX_BATCH]),
            late_exchanges=int(s[S.LATE_EXCHANGES]),
            pulses_dropped=int(s[S.PULSES_DROPPED]),
            horizon_ticks=int(s[S.HORIZON_TICKS]),
            horizon_deepest=int(s[S.HORIZON_DEEPEST]),
            ready=bool(s[S.READY]),
            velocity_m_s=float(s[S.VELOCITY_M_S]),
            seq=self.ring.next_seq,
        )
