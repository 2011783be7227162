"""An axis's loop process as the server sees it: start it, talk to it, watch it, replace it.

Commands go down a pipe, written by the request without ever blocking (a backlog waits for a
flusher thread when the pipe is full); Stop and E-STOP also ring doorbells in shared memory,
which the loop reads at every tick. Events come up another pipe to a pump thread. A watchdog
thread looks at the loop's heartbeat every few milliseconds: a process that ended, a loop that
has not ticked for as long as its stage can go unattended (`hang_limit_s`), or an E-STOP not
taken within ESTOP_ACK_S is killed and replaced by a new process that starts latched in fault
with the cause, so the state stays readable, the drives are at zero (a board's horizon and
watchdog see to it when the process that drove it is gone) and Reset works as after any fault.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from multiprocessing.connection import Connection
from typing import Any

from backend.hardware import rtsched
from backend.hardware.stage import TICK_S
from backend.runtime import commands as cmd
from backend.runtime.pipe import PipeWriter
from backend.runtime.shared import AxisShared
from backend.runtime.worker import Failed, LoopSpec, Ready, main

# A loop is hung when its stage can no longer go on without it. A board on its own clock plays
# the plan it was sent: the loop is hung when that plan would run out (the board then zeroes its
# drives by itself), never sooner, at whatever priority the loop got. A lockstep board goes on
# only when the loop does, and zeroes its drives after the wire protocol's heartbeat watchdog,
# UNTIMED_HANG_S: the loop is hung then. A fixed 50 ms limit replaced a loop that the compose
# demo's busy host paused for 87 ms while its board still had 13 ms of a 100 ms plan to play.
UNTIMED_HANG_S = 0.25
# The simulator moves only when its loop ticks: a pause moves nothing, so a silent loop is hung
# only if it is stopped (SIGSTOP, a debugger) or busy without ticking (a hung integrator) after
# UNTIMED_HANG_S; one the machine did not run (runnable, or waiting) is given SIM_HANG_S. Beside
# the parallel suite a simulator's loop went 939 ms without a tick and was replaced, faulting
# the stage of a busy machine for nothing.
SIM_HANG_S = 3.0
SPINNING_CPU_SHARE = 0.5  # silent, yet on the CPU this much of the time: busy, not ticking
ESTOP_ACK_S = 0.05  # an e-stop the loop has not taken within this is forced
WATCH_S = 0.005
# A heartbeat this recent needs no look at the process: the watchdog's pass at rest is a read
# of shared memory, not of /proc (that was 4.5 % of a core for each idle axis).
FRESH_S = 0.02
START_TIMEOUT_S = 60.0
_CTX = mp.get_context("spawn")


_PF_EXITING = 0x4  # /proc/PID/stat's flags: the process has begun to exit
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _stat(pid: int | None) -> tuple[str, int, float] | None:
    """A process's state letter, flags and CPU time (s) from /proc/PID/stat; None if gone."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(") ", 1)[1].split()
        return fields[0], int(fields[6]), (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS
    except (OSError, IndexError, ValueError):
        return None


def _ending(pid: int | None) -> bool:
    """The process is ending (killed, exiting, a zombie), though not yet reaped. Tearing down
    a process with locked memory takes tens of milliseconds, in which it neither ticks nor is
    a zombie yet: its flags say it is exiting (a SIGKILLed loop read as hung without this)."""
    stat = _stat(pid)
    return stat is not None and (stat[0] in ("Z", "X") or bool(stat[1] & _PF_EXITING))


def hang_limit_s(ready: Ready) -> float:
    """How long the loop of this stage may go without an exchange before it is hung: the plan
    a board on its own clock was sent, else the heartbeat watchdog's time."""
    if ready.board_realtime:
        return ready.horizon_ticks * TICK_S
    return UNTIMED_HANG_S


def waits_for_loop(ready: Ready) -> bool:
    """The simulator: its time goes on only when the loop ticks."""
    return ready.stage_url == "sim"


class LoopStartError(RuntimeError):
    """The loop process could not start its stage; the message is its reason."""


class _Sender:
    """Commands down the pipe, written at once by the caller without ever blocking (the lock
    is held only for a non-blocking write): what does not fit waits in a backlog that a flusher
    thread writes as the loop reads."""

    def __init__(self, conn: Connection) -> None:
        self._pipe = PipeWriter(conn)
        self._lock = threading.Lock()
        self.waiting = threading.Event()  # set while a backlog waits for the flusher

    def send(self, command: object) -> None:
        with self._lock:
            self._pipe.write(command)
            if self._pipe.waiting:
                self.waiting.set()

    def flush(self) -> bool:
        """Write what waits; True if anything still waits."""
        with self._lock:
            left = self._pipe.flush()
            if not left:
                self.waiting.clear()
            return left

    def close(self) -> None:
        self._pipe.close()


class LoopProcess:
    def __init__(
        self,
        spec: LoopSpec,
        shared: AxisShared,
        on_event: Callable[[float, object], None],
        on_lost: Callable[[str], None],
        restart_spec: Callable[[LoopSpec, str], LoopSpec] | None = None,
    ) -> None:
        self.spec = spec
        self.shared = shared
        self._on_event = on_event
        self._on_lost = on_lost
        self._restart_spec = restart_spec or (lambda s, reason: replace(s, fault=reason))
        self._proc: Any = None
        self._commands: _Sender | None = None
        self._events: Connection | None = None
        self._ready = threading.Event()
        self._lock = threading.Lock()  # start/restart/close, never held by a request
        self._closing = False
        self._estop_due: float | None = None
        self.ready: Ready | None = None
        self.failure: str | None = None
        self.lost: str | None = None  # the latest cause the watchdog acted on
        self.restarts = 0
        self.hang_s = UNTIMED_HANG_S  # the running loop's (hang_limit_s), once it is ready
        # The heartbeat a silence began after, and (when, CPU time) of the loop as it began.
        self._silent_since = 0.0
        self._silent_cpu: tuple[float, float] | None = None
        self._threads: list[threading.Thread] = []

    # --- life ----------------------------------------------------------------------------------
    def start(self, timeout_s: float = START_TIMEOUT_S) -> Ready:
        self._spawn(self.spec)
        if not self._ready.wait(timeout_s):
            self._kill()
            raise LoopStartError(f"the control loop of axis {self.spec.axis} did not start")
        if self.ready is None:
            raise LoopStartError(self.failure or "the control loop ended at start")
        for target, name in ((self._flush_loop, "commands"), (self._watch, "loop-watchdog")):
            t = threading.Thread(target=target, name=f"{name}-{self.spec.axis}", daemon=True)
            t.start()
            self._threads.append(t)
        return self.ready

    def _spawn(self, spec: LoopSpec) -> None:
        commands_rx, commands_tx = _CTX.Pipe(duplex=False)
        events_rx, events_tx = _CTX.Pipe(duplex=False)
        proc = _CTX.Process(
            target=main,
            args=(spec, commands_rx, events_tx),
            name=f"piezo-loop-{spec.axis}",
            daemon=True,
        )
        self._ready.clear()
        self.ready = None
        self.failure = None
        self.shared.clear_heartbeat()
        with rtsched.one_blas_thread_for_children():  # the loop process, not the server
            proc.start()
        commands_rx.close()
        events_tx.close()
        self._proc, self._commands, self._events = proc, _Sender(commands_tx), events_rx
        pump = threading.Thread(
            target=self._pump, args=(events_rx,), name=f"events-{spec.axis}", daemon=True
        )
        pump.start()

    def close(self, timeout_s: float = 5.0) -> None:
        """Shutdown (drives to zero in the loop), then wait; kill if it does not end."""
        with self._lock:
            self._closing = True
            self.send(cmd.Shutdown())
            proc = self._proc
            if proc is not None:
                deadline = time.monotonic() + timeout_s
                while proc.is_alive() and time.monotonic() < deadline:
                    if self._commands is not None:
                        self._commands.flush()
                    proc.join(0.02)
                if proc.is_alive():
                    self._kill()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive() and self.ready is not None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    # --- talking -----------------------------------------------------------------------------
    def send(self, command: object) -> None:
        """A command for the loop, down its pipe at once (never blocks)."""
        sender = self._commands
        if sender is not None:
            sender.send(command)

    def estop(self) -> None:
        """The doorbell first (read at every tick, no parsing), then the watchdog's deadline."""
        self.shared.ring_estop()
        self._estop_due = time.monotonic() + ESTOP_ACK_S

    def stop(self) -> None:
        self.shared.ring_stop()

    def _flush_loop(self) -> None:
        """Whatever did not fit in the pipe at once, written as the loop drains it (every ms
        while some waits; asleep while none does)."""
        while not self._closing:
            sender = self._commands
            if sender is None:
                time.sleep(0.005)
            elif sender.flush():
                time.sleep(0.001)
            else:
                sender.waiting.wait(0.1)  # a new sender after a restart: seen within 0.1 s

    def _pump(self, conn: Connection) -> None:
        while True:
            try:
                wall, event = conn.recv()
            except (EOFError, OSError):
                if self.ready is None and self.failure is None:
                    self.failure = "the control loop process ended at start"
                    self._ready.set()
                return
            if isinstance(event, Ready):
                self.hang_s = hang_limit_s(event)
                self.ready = event
                self._ready.set()
            elif isinstance(event, Failed):
                self.failure = event.message
                self._ready.set()
            self._on_event(wall, event)

    # --- the watchdog ------------------------------------------------------------------------
    def _watch(self) -> None:
        last = time.monotonic()
        while not self._closing:
            time.sleep(WATCH_S)
            now = time.monotonic()
            late = now - last > self.hang_s / 2  # this thread was not running: judge nothing
            last = now
            if self._closing or late or self.ready is None:
                continue
            reason = self._verdict(now)
            if reason is not None:
                self._replace(reason)
                last = time.monotonic()

    def _verdict(self, now: float) -> str | None:
        proc = self._proc
        beat = self.shared.heartbeat()
        if beat > 0.0 and now - beat < FRESH_S and self._estop_due is None:
            return None  # ticking: nothing to look at (a dead process stops ticking first)
        if proc is not None and (not proc.is_alive() or _ending(proc.pid)):
            return self._ended(proc)
        if beat != self._silent_since:
            self._silent_since, self._silent_cpu = beat, None
        silence = now - beat
        if beat > 0.0 and silence > self.hang_s / 2 and self._silent_cpu is None:
            stat = _stat(proc.pid if proc is not None else None)
            self._silent_cpu = (now, stat[2]) if stat is not None else (now, 0.0)
        if beat > 0.0 and silence > self.hang_s and not self._only_unscheduled(now, silence):
            return (
                f"control loop stopped ticking: no exchange for {silence * 1e3:.0f} ms "
                f"(limit {self._limit_s(now, silence) * 1e3:g} ms)"
            )
        due = self._estop_due
        if due is not None:
            seen = self.shared.read().estop_seen
            if seen >= self.shared.estop_rung:
                self._estop_due = None
            elif now > due:
                return f"e-stop: the control loop did not take it within {ESTOP_ACK_S * 1e3:g} ms"
        return None

    def _only_unscheduled(self, now: float, silence: float) -> bool:
        """A simulator's loop silent for under SIM_HANG_S that is neither stopped nor busy: the
        machine did not run it (or it waits), and its stage waits with it."""
        ready, proc = self.ready, self._proc
        if ready is None or proc is None or not waits_for_loop(ready) or silence > SIM_HANG_S:
            return False
        stat = _stat(proc.pid)
        if stat is None or stat[0] in ("T", "t"):
            return False
        since = self._silent_cpu
        if since is not None and now - since[0] >= self.hang_s / 2:
            share = (stat[2] - since[1]) / (now - since[0])
            if share >= SPINNING_CPU_SHARE:
                return False
        return True

    def _limit_s(self, now: float, silence: float) -> float:
        ready = self.ready
        if ready is not None and waits_for_loop(ready) and silence > SIM_HANG_S:
            return SIM_HANG_S
        return self.hang_s

    @staticmethod
    def _ended(proc: Any) -> str:
        proc.join(5.0)  # a process with locked memory takes a while to be torn down
        code = proc.exitcode
        if code is not None and code < 0:
            with contextlib.suppress(ValueError):
                return f"control loop process killed by {signal.Signals(-code).name}"
        return f"control loop process ended (exit status {code})"

    def _replace(self, reason: str) -> None:
        """Kill what is there, report the loss, start a new loop latched with the cause."""
        with self._lock:
            if self._closing:
                return
            self.lost = reason
            self._estop_due = None
            self._kill()
            self._on_lost(reason)
            spec = self._restart_spec(self.spec, reason)
            self.restarts += 1
            self._spawn(spec)
        if not self._ready.wait(START_TIMEOUT_S) or self.ready is None:
            self.failure = self.failure or "the replacement control loop did not start"
            self._on_lost(f"{reason}; {self.failure}")

    def _kill(self) -> None:
        proc = self._proc
        if proc is not None and proc.is_alive():
            proc.kill()
            proc.join(5.0)
        if self._commands is not None:
            self._commands.close()
        if self._events is not None:
            with contextlib.suppress(OSError):
                self._events.close()
        self._commands = None
