"""The loop process of one axis: its stage driver, servo and clock, alone in an interpreter.

Started by the server (`LoopProcess`) with the spawn method; it shares no GIL with the web
server. It asks for real-time priority, locked memory and no garbage collector, builds its stage
(the simulator, or a board over the wire protocol), and then runs one exchange per tick on
absolute deadlines: the doorbells (E-STOP, Stop) and the commands that came, the readings that
arrived, a servo tick on each, the plan out. After a late wake-up it catches up: a simulation
by running the missed ticks back to back, a board on its own clock by taking the readings it
kept. It writes the state into shared memory after every exchange and sends events (moves,
answers, faults) through a pipe, written without blocking so the tick never waits on it.

It ends on Shutdown, SIGTERM, or when the server goes away (its pipe closes, or the parent
dies: PR_SET_PDEATHSIG), always with both drives at zero.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import select
import signal
import time
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from backend.control.model import NominalModel
from backend.hardware import rtsched
from backend.hardware.stage import Stage
from backend.records import MoveStatus
from backend.runtime import commands as cmd
from backend.runtime.pipe import PipeWriter
from backend.runtime.servo import Servo
from backend.runtime.shared import AxisShared, S

_PR_SET_PDEATHSIG = 1
MAX_ERRORS = 20  # consecutive tick errors before the process gives up (the server restarts it)
STATS_PERIOD_S = 0.5
PHASE_TARGET_S = 150e-6  # the console asks for readings this far into the board's tick
PHASE_GAIN = 0.05
PHASE_STEP_S = 20e-6


@dataclass(frozen=True, slots=True)
class StageSpec:
    """How the loop process builds its stage: "sim" (with a plant) or a board's URL."""

    url: str = "sim"
    plant: dict[str, Any] | None = None  # StageParams values; None: the reference plant
    seed: int = 0
    initial_position_m: float = 0.0
    start_time_s: float = 0.0
    horizon_ticks: int | None = None  # a board on its own clock: None, the link's default

    @property
    def simulated(self) -> bool:
        return self.url == "sim"


@dataclass(frozen=True, slots=True)
class LoopSpec:
    axis: str
    stage: StageSpec
    config: cmd.ServoConfig
    shared_path: str
    fault: str | None = None  # start latched (a restart after the loop died or hung)
    rt_priority: int | None = rtsched.DEFAULT_PRIORITY
    model: NominalModel | None = None  # a commissioned stage's; None: the nominal model


@dataclass(frozen=True, slots=True)
class Ready:
    """The loop runs: what it got from the OS, what its stage is."""

    pid: int
    realtime: dict[str, object]
    realtime_text: str
    stage_name: str
    stage_url: str
    board_realtime: bool
    horizon_ticks: int


@dataclass(frozen=True, slots=True)
class Failed:
    """The loop could not start (a stage that cannot be reached): the message says why."""

    message: str


@dataclass(frozen=True, slots=True)
class Stats:
    link: dict[str, Any] | None


@dataclass(frozen=True, slots=True)
class StallReplay:
    replay: dict[str, Any]


def _block(*slots: S) -> slice:
    """The state's slots _publish writes in one go: consecutive in S (checked at import)."""
    first = int(slots[0])
    if [int(x) for x in slots] != list(range(first, first + len(slots))):
        raise ImportError(f"the slots {[x.name for x in slots]} are not consecutive in S")
    return slice(first, first + len(slots))


# One slice assignment each, in _publish's order: written an item at a time, indexed by the
# IntEnum S, the state cost 19 us a tick, as much as the servo's tick and the simulator's.
_BLOCK_A = _block(
    S.MODE,
    S.POSITION_M,
    S.TARGET_M,
    S.CURRENT_A,
    S.VCM_V,
    S.PZT_V,
    S.TIME_S,
    S.PULSES,
    S.IN_POSITION,
    S.FAULTS,
    S.LAG_S,
    S.OVERRUNS,
    S.ITERATIONS,
    S.HEARTBEAT,
    S.ESTOP_SEEN,
    S.STOP_SEEN,
)
_BLOCK_B = _block(S.PID, S.TICKS, S.MAX_BATCH, S.LATE_EXCHANGES, S.PULSES_DROPPED, S.HORIZON_TICKS)
_BLOCK_C = _block(S.READY, S.VELOCITY_M_S)


def build_stage(spec: StageSpec, host_realtime: bool = True) -> Stage:
    """The stage a spec names; host_realtime: whether this process got real-time priority (a
    board's default command horizon is longer where it did not)."""
    if spec.simulated:
        from backend.hardware.sim_stage import SimulatedStage, plant_from_values

        params = plant_from_values(spec.plant)
        return SimulatedStage(
            params,
            seed=spec.seed,
            initial_position_m=spec.initial_position_m,
            start_time_s=spec.start_time_s,
        )
    from backend.hardware.device import DeviceStage
    from backend.hardware.transport import transport_for

    return DeviceStage(
        transport_for(spec.url), horizon_ticks=spec.horizon_ticks, host_realtime=host_realtime
    )


def _die_with_parent() -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass  # not Linux: the closed pipe still ends the loop


def _phase_correction(phase_s: float | None, tick_s: float) -> float:
    """Lock the loop's deadlines to just after the board's tick starts: fresh readings in, the
    plan back while the tick is young. A small step per exchange toward PHASE_TARGET_S."""
    if phase_s is None:
        return 0.0
    error = phase_s - PHASE_TARGET_S
    if error > 0.5 * tick_s:
        error -= tick_s  # early for the next tick rather than late for this one
    step = PHASE_GAIN * error
    return -min(max(step, -PHASE_STEP_S), PHASE_STEP_S)


class _Outbox(PipeWriter):
    """Events to the server on the pipe, each with the time it happened, written without
    blocking by the loop's own thread: a second thread would hold the GIL at normal priority
    (an inversion that stalled the loop for tens of ms), and a full pipe must never stop a
    tick."""

    def put(self, event: object) -> None:
        self.write((time.monotonic(), event))

    def close(self, linger_s: float = 1.0) -> None:
        super().close(linger_s)


def main(spec: LoopSpec, commands: Connection, events: Connection) -> None:
    """The loop process's entry point."""
    _die_with_parent()
    running = [True]

    def on_term(*_: object) -> None:
        running[0] = False

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the server, which stops us
    outbox = _Outbox(events)
    shared = AxisShared.attach(spec.shared_path)
    # Priority, locked memory and the collector first: locking takes a while, and a board on
    # its own clock would run on unattended meanwhile if its link were open already.
    sched = rtsched.make_realtime(spec.rt_priority)
    try:
        stage = build_stage(spec.stage, host_realtime=sched.granted)
    except Exception as exc:  # a stage that cannot be built or reached: say why and end
        outbox.put(Failed(str(exc) or repr(exc)))
        outbox.close()
        return
    fault = spec.fault
    found = getattr(stage, "found_text", lambda: None)()
    if found and fault:
        fault = f"{fault}; {found}"
    try:
        model = spec.model or NominalModel.reference()
        servo = Servo(stage, spec.config, model, shared.ring, outbox.put, fault)
        _Clock(stage, servo, shared, commands, outbox, spec, running).run(sched)
    finally:
        stage.zero_drives()
        with contextlib.suppress(Exception):  # ending anyway: the board's watchdog covers it
            stage.advance()  # the zero plan reaches a board before the link closes
        stage.close()
        outbox.close()


class _Clock:
    """Absolute deadlines, one exchange each; the state into shared memory after each."""

    def __init__(
        self,
        stage: Stage,
        servo: Servo,
        shared: AxisShared,
        commands: Connection,
        outbox: _Outbox,
        spec: LoopSpec,
        running: list[bool],
    ) -> None:
        self.stage, self.servo, self.shared = stage, servo, shared
        self.commands, self.outbox, self.spec, self.running = commands, outbox, spec, running
        self.estop_seen = shared.estop_rung
        self.stop_seen = shared.stop_rung
        self.overruns = 0
        self.iterations = 0
        self.ticks = 0
        self.max_batch = 0
        self.late = 0
        self.errors = 0
        self.pid = os.getpid()
        self.timed: list[cmd.Move] = []  # coordinated moves waiting for their tick
        self.timed_due = math.inf  # the earliest start among them (inf: none)
        # Commands waiting: one poll(2) on the pipe a tick (Connection.poll builds a selector
        # each call, about a tenth of the tick's work at rest).
        self._waiting = select.poll()
        self._waiting.register(commands.fileno(), select.POLLIN)

    def run(self, sched: rtsched.Realtime) -> None:
        stage, servo, shared = self.stage, self.servo, self.shared
        stage.keepalive = lambda: shared.set_heartbeat(time.monotonic())
        url = getattr(stage, "url", "sim")
        n = stage.collect()
        if n:
            servo.observe(stage.readings[n - 1])
        # This loop's state in the shared block before the console hears it runs: on Ready the
        # console drops what it said for a lost loop (a replacement's latched fault), and the
        # block still held the killed loop's last sample (mode rough, seen with two CPU hogs).
        self._publish(0.0, time.monotonic())
        self.outbox.put(
            Ready(
                pid=self.pid,
                realtime=sched.as_dict(),
                realtime_text=sched.describe(),
                stage_name=stage.name,
                stage_url=url,
                board_realtime=stage.realtime,
                horizon_ticks=stage.horizon_ticks,
            )
        )
        tick_s = stage.tick_s
        realtime = stage.realtime
        t0 = time.perf_counter()
        k = 0
        next_stats = 0.0
        perf, sleep, mono = time.perf_counter, time.sleep, time.monotonic
        to_mono = mono() - perf()  # a deadline on the monotonic clock other processes read
        while self.running[0]:
            due = t0 + k * tick_s
            now = perf()
            if now < due:
                sleep(due - now)
                now = perf()
            lag = now - due
            shared.add_lag(lag)
            if lag > tick_s:
                self.overruns += 1
            if not self._inbox():
                break
            if due + to_mono >= self.timed_due:  # nothing to look at until the first is due
                self._release(due + to_mono)
            try:
                stage.refresh()
                n = stage.collect()
                readings = stage.readings
                for i in range(n):
                    servo.tick(readings[i], i == n - 1)
                if n == 0:
                    servo.resend()
                stage.advance()
                self.errors = 0
            except Exception as exc:  # a defect: the stage safe, the fault latched, go on
                self.errors += 1
                stage.zero_drives()
                detail = traceback.format_exception_only(exc)[-1].strip()
                servo.fault_now(f"control loop error: {detail}")
                if self.errors >= MAX_ERRORS:
                    raise
                n = 0
            self.ticks += n
            self.max_batch = max(self.max_batch, n)
            if n > 1:
                self.late += 1
            self._publish(lag, mono())
            self._replay()
            self.outbox.flush()
            if now >= next_stats:
                next_stats = now + STATS_PERIOD_S
                self.outbox.put(Stats(stage.link_stats()))
            k += 1
            if realtime:
                t0 += _phase_correction(getattr(stage, "phase_s", None), tick_s)
                if lag > tick_s:
                    # A board keeps its own clock: skip the deadlines missed, do not rush them.
                    k = int((perf() - t0) / tick_s) + 1

    def _inbox(self) -> bool:
        """The doorbells first, then the commands; False on Shutdown or a closed pipe."""
        shared, servo = self.shared, self.servo
        rung = shared.estop_rung
        if rung != self.estop_seen:
            self.estop_seen = rung
            servo.command(cmd.Estop())
            self._drop_timed("e-stop")
        rung = shared.stop_rung
        if rung != self.stop_seen:
            self.stop_seen = rung
            servo.command(cmd.Stop())
            self._drop_timed("stop")
        try:
            while self._waiting.poll(0):
                c = self.commands.recv()
                if isinstance(c, cmd.Shutdown):
                    return False
                if isinstance(c, cmd.Move | cmd.JogVelocity) and self._stopped_since(c):
                    continue
                if isinstance(c, cmd.Move) and c.start_mono > 0.0:
                    self.timed.append(c)
                    self.timed_due = min(self.timed_due, c.start_mono)
                    continue
                if isinstance(c, (cmd.Stop, cmd.Estop)) and self.timed:
                    self._drop_timed("stop" if isinstance(c, cmd.Stop) else "e-stop")
                try:
                    servo.command(c)
                except (ValueError, NotImplementedError) as exc:
                    servo.fault_now(f"command {type(c).__name__} failed: {exc}")
        except (EOFError, OSError):
            return False  # the server is gone
        return True

    def _stopped_since(self, c: cmd.Move | cmd.JogVelocity) -> bool:
        """A Stop was rung after the move or jog was sent (the doorbell, read first, may have
        come in the same tick): it ends unstarted (a move: stopped), and the table stays
        halted where that Stop left it."""
        if c.stops_before is None or c.stops_before >= self.stop_seen:
            return False
        if isinstance(c, cmd.JogVelocity):
            return True
        move = c
        self.outbox.put(
            cmd.MoveEnded(
                move.move_id,
                MoveStatus.STOPPED,
                "stop (sent after this move, before it started)",
                self.shared.ring.next_seq,
                self.servo.time_s,
            )
        )
        return True

    def _drop_timed(self, why: str) -> None:
        for move in self.timed:
            self.outbox.put(
                cmd.MoveEnded(
                    move.move_id,
                    MoveStatus.STOPPED,
                    f"{why} before the move's start",
                    self.shared.ring.next_seq,
                    self.servo.time_s,
                )
            )
        self.timed = []
        self.timed_due = math.inf

    def _release(self, due_mono: float) -> None:
        """The timed moves whose tick this is, to the servo; the newest per axis wins, as
        moves sent at once would (a Stop or E-STOP meanwhile drops them all)."""
        ready = [m for m in self.timed if m.start_mono <= due_mono]
        if not ready:
            return
        self.timed = [m for m in self.timed if m.start_mono > due_mono]
        self.timed_due = min((m.start_mono for m in self.timed), default=math.inf)
        for move in ready:
            self.servo.command(move)
            self.outbox.put(cmd.MoveReleased(move.move_id, due_mono))

    def _publish(self, lag_s: float, now_mono: float) -> None:
        servo, shared, stage = self.servo, self.shared, self.stage
        ctrl = servo.controller
        s = shared.begin_write()
        v = ctrl.velocity_m_per_s
        s[_BLOCK_A] = (
            servo.mode.code,
            servo.position_m,
            servo.target_m,
            servo.current_a,
            servo.vcm_voltage_v,
            servo.pzt_voltage_v,
            servo.time_s,
            ctrl.pulses,
            1.0 if servo.in_position else 0.0,
            servo.faults,
            lag_s,
            self.overruns,
            self.iterations,
            now_mono,
            self.estop_seen,
            self.stop_seen,
        )
        s[_BLOCK_B] = (
            self.pid,
            self.ticks,
            self.max_batch,
            self.late,
            stage.pulses_dropped,
            stage.horizon_ticks,
        )
        s[_BLOCK_C] = (1.0, v if math.isfinite(v) else 0.0)
        if servo.fault_changed:
            shared.write_text(servo.fault)
            servo.fault_changed = False
        shared.end_write()
        self.iterations += 1

    def _replay(self) -> None:
        replay = getattr(self.stage, "stall_replay", None)
        if replay is not None:
            self.stage.stall_replay = None  # type: ignore[attr-defined]
            self.outbox.put(StallReplay(replay))
