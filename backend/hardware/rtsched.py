"""Real-time scheduling for the processes that keep a clock (the control loop, the emulated
board): SCHED_FIFO priority, memory locked, the garbage collector out of the way. Each is asked
for and taken where the OS permits it; what was obtained is reported, never assumed.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
from collections.abc import Iterator
from dataclasses import dataclass

DEFAULT_PRIORITY = 50
# An emulated board stands for separate hardware: above the console's loops, so that a loop's
# tick never holds up a board's answer (on one machine they share the cores).
BOARD_PRIORITY = DEFAULT_PRIORITY + 10
_MCL_CURRENT, _MCL_FUTURE = 1, 2
# A process that keeps a clock does its linear algebra (the simulator's propagators) in its own
# thread. A BLAS pool started after the process took SCHED_FIFO inherits it: two control loops
# starting at once on two cores each spun at real-time priority waiting for a pool worker that
# could never run (the machine stood still for minutes). Read when the BLAS library loads: set
# in the environment of such a process before it imports numpy (`one_blas_thread`).
ONE_BLAS_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def one_blas_thread() -> None:
    """This process's children (and this process, if numpy is not loaded yet) use one BLAS
    thread; a user's own setting is replaced: a clock's process never waits on a pool."""
    os.environ.update(ONE_BLAS_THREAD)


@contextlib.contextmanager
def one_blas_thread_for_children() -> Iterator[None]:
    """One BLAS thread for the processes started inside this block only: this process's own
    environment is as it was after (a server starting a loop keeps the user's setting for the
    other programs it runs)."""
    before = {name: os.environ.get(name) for name in ONE_BLAS_THREAD}
    os.environ.update(ONE_BLAS_THREAD)
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@dataclass(frozen=True, slots=True)
class Realtime:
    """What a process got: its scheduling policy, priority, locked memory, collector state."""

    policy: str  # "SCHED_FIFO" or "SCHED_OTHER"
    priority: int
    memory_locked: bool
    gc_frozen: bool
    refused: str | None = None  # why real-time priority was not granted

    @property
    def granted(self) -> bool:
        return self.policy == "SCHED_FIFO"

    def describe(self) -> str:
        if self.granted:
            prio = f"SCHED_FIFO priority {self.priority}"
        else:
            prio = f"normal priority ({self.refused or 'not asked'})"
        lock = "memory locked" if self.memory_locked else "memory not locked"
        return f"{prio}, {lock}, garbage collector {'off' if self.gc_frozen else 'on'}"

    def as_dict(self) -> dict[str, object]:
        return {
            "policy": self.policy,
            "priority": self.priority,
            "memory_locked": self.memory_locked,
            "gc_frozen": self.gc_frozen,
            "refused": self.refused,
        }


def set_fifo(priority: int) -> str | None:
    """SCHED_FIFO at `priority` for this process; None on success, else why not."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO not permitted: {getattr(exc, 'strerror', None) or exc}"
    return None


def lock_memory() -> bool:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page faults in the tick."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        return int(libc.mlockall(_MCL_CURRENT | _MCL_FUTURE)) == 0
    except (OSError, AttributeError):
        return False


def freeze_gc() -> None:
    """Collect once, move what survives out of the collector's sight, and turn it off: the
    loop allocates no cycles, so nothing is left for it to find."""
    gc.collect()
    gc.freeze()
    gc.disable()


def make_realtime(priority: int | None = DEFAULT_PRIORITY) -> Realtime:
    """Ask for everything (priority None: only the collector); report what was granted."""
    refused: str | None = "not asked"
    if priority is not None:
        refused = set_fifo(priority)
    locked = lock_memory() if priority is not None else False
    freeze_gc()
    granted = refused is None
    return Realtime(
        policy="SCHED_FIFO" if granted else "SCHED_OTHER",
        priority=priority if granted and priority is not None else 0,
        memory_locked=locked,
        gc_frozen=True,
        refused=refused,
    )
