"""An axis, as the server holds it: its loop process (stage driver, servo, clock), its telemetry
ring in shared memory, its limits and choices (`ServoConfig`, owned here and pushed to the loop),
and its bounded registry of moves.

Requests call the methods here after validation; none waits on the loop except `reset` and
`configure`, which need the loop's answer (it judges them against the stage's state at a tick)
and wait for it with a timeout. The loop's events arrive on a pump thread and update the
registry; a finished move goes to `on_move_finished` (the recorder computes its metrics).
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Generic, Protocol, TypeVar

from backend.control.model import NominalModel
from backend.records import Mode, MoveStatus
from backend.runtime import commands as cmd
from backend.runtime.loopproc import LoopProcess
from backend.runtime.servo import um
from backend.runtime.shared import AxisShared, StateView
from backend.runtime.worker import LoopSpec, Ready, StageSpec, StallReplay, Stats

ANSWER_TIMEOUT_S = 2.0
EXPERIMENT_TIMEOUT_S = 30.0  # the longest experiment of commissioning takes a few seconds
MOVES_KEPT = 1000  # finished moves the registry remembers (the store keeps them all)
# A coordinated move is as its first axis in this order (settled only when every axis is).
_GROUP_ORDER = (
    MoveStatus.MOVING,
    MoveStatus.QUEUED,
    MoveStatus.FAILED,
    MoveStatus.STOPPED,
    MoveStatus.SUPERSEDED,
)


class NoAnswer(RuntimeError):  # noqa: N818 - a 503, as a client sees it
    """The loop did not answer in time (it is being replaced, or hung)."""


@dataclass(slots=True)
class MoveRecord:
    move_id: str
    axis: str
    target_m: float
    client: str
    received_mono: float
    received_wall: float
    status: MoveStatus = MoveStatus.QUEUED
    start_m: float = math.nan
    start_seq: int = -1
    end_seq: int = -1
    start_stage_s: float = math.nan
    end_stage_s: float = math.nan
    actuated_mono: float = math.nan
    released_mono: float = math.nan  # a coordinated move: the deadline of its first tick
    reason: str | None = None
    metrics: dict[str, Any] | None = None

    @property
    def finished(self) -> bool:
        return not self.status.running

    def as_dict(self) -> dict[str, Any]:
        latency = self.actuated_mono - self.received_mono
        return {
            "move_id": self.move_id,
            "axis": self.axis,
            "status": str(self.status),
            "target_um": um(self.target_m),
            "start_um": None if math.isnan(self.start_m) else um(self.start_m),
            "client": self.client,
            "reason": self.reason,
            "command_latency_ms": None if math.isnan(latency) else latency * 1e3,
            "metrics": self.metrics,
        }


class _Finishing(Protocol):
    move_id: str

    @property
    def finished(self) -> bool: ...


T = TypeVar("T", bound=_Finishing)


class MoveRegistry(Generic[T]):
    """Moves by id: every one still running, the last `keep` finished."""

    def __init__(self, keep: int = MOVES_KEPT) -> None:
        self._moves: OrderedDict[str, T] = OrderedDict()
        self._keep = keep
        self._lock = threading.Lock()

    def add(self, record: T) -> None:
        with self._lock:
            self._moves[record.move_id] = record
            excess = len(self._moves) - self._keep
            if excess > 0:
                for key in [k for k, m in self._moves.items() if m.finished][:excess]:
                    del self._moves[key]

    def get(self, move_id: str) -> T | None:
        with self._lock:
            return self._moves.get(move_id)

    def recent(self, count: int) -> list[T]:
        with self._lock:
            return list(self._moves.values())[-count:]

    def __len__(self) -> int:
        return len(self._moves)


class Axis:
    def __init__(
        self,
        name: str,
        stage: StageSpec,
        config: cmd.ServoConfig,
        sensor_range_m: tuple[float, float],
        rt_priority: int | None = 50,
        on_move_finished: Callable[[MoveRecord], None] | None = None,
        on_replay: Callable[[str, dict[str, Any]], None] | None = None,
        model: NominalModel | None = None,
        model_source: str = "nominal",
    ) -> None:
        self.name = name
        self.model = model or NominalModel.reference()
        self.model_source = model_source
        self.stage_spec = stage
        self.config = config
        self.sensor_min_m, self.sensor_max_m = sensor_range_m
        self.moves: MoveRegistry[MoveRecord] = MoveRegistry()
        self._on_move_finished = on_move_finished or (lambda _m: None)
        self._on_replay = on_replay or (lambda _axis, _replay: None)
        self._answers: dict[int, tuple[threading.Event, list[Any]]] = {}
        self._ids = itertools.count(1)
        self._rt_priority = rt_priority
        self.shared = AxisShared.create(name)
        self.ring = self.shared.ring
        self.link: dict[str, Any] | None = None
        self.lost: str | None = None  # why the loop was replaced, until its replacement runs
        self.loop = LoopProcess(
            LoopSpec(name, stage, config, self.shared.path, None, rt_priority, model),
            self.shared,
            self._event,
            self._lost,
            self._restart_spec,
        )

    # --- life ----------------------------------------------------------------------------------
    def start(self) -> Ready:
        return self.loop.start()

    def close(self) -> None:
        """The loop ended (drives at zero); the shared memory's file removed."""
        self.loop.close()
        self.shared.close()

    @property
    def ready(self) -> Ready | None:
        return self.loop.ready

    # --- commands ------------------------------------------------------------------------------
    def move(self, target_m: float, client: str, start_mono: float = 0.0) -> MoveRecord:
        record = MoveRecord(
            move_id=f"{next(self._ids):04d}-{time.time_ns() & 0xFFFFFF:06x}",
            axis=self.name,
            target_m=target_m,
            client=client,
            received_mono=time.monotonic(),
            received_wall=time.time(),
        )
        self.moves.add(record)
        stops = self.shared.stop_rung  # read before sending: a Stop after this one ends it
        self.loop.send(cmd.Move(record.move_id, target_m, start_mono, stops))
        return record

    def jog(self, velocity_m_s: float) -> None:
        self.loop.send(cmd.JogVelocity(velocity_m_s, self.shared.stop_rung))

    def jog_stop(self) -> None:
        self.loop.send(cmd.JogStop())

    def stop(self) -> None:
        self.loop.stop()

    @property
    def halts(self) -> int:
        """How many stops and e-stops this axis has been sent: a hold-to-jog that one of them
        ended stays ended (its renewals do not start it again)."""
        return self.shared.stop_rung + self.shared.estop_rung

    def estop(self) -> None:
        self.loop.estop()

    def inject(self, fault: str) -> None:
        self.loop.send(cmd.InjectFault(fault))

    def clear_faults(self) -> None:
        self.loop.send(cmd.ClearFaults())

    def reset(self) -> cmd.Answer:
        return self._ask(cmd.Reset)

    def configure(self, config: cmd.ServoConfig) -> cmd.Answer:
        answer = self._ask(lambda cmd_id: cmd.Configure(cmd_id, config))
        if answer.ok:
            self.config = config
            self.loop.spec = replace(self.loop.spec, config=config)
        return answer

    def use_model(self, model: NominalModel, source: str) -> cmd.Answer:
        """The controller built on `model` from now on (refused unless at rest), and by a
        loop started again after a kill."""
        answer = self._ask(lambda cmd_id: cmd.UseModel(cmd_id, model))
        if answer.ok:
            self.model, self.model_source = model, source
            self.loop.spec = replace(self.loop.spec, model=model)
        return answer

    def run_experiment(self, kind: str, args: tuple[float, ...]) -> cmd.ExperimentEnded:
        """One experiment of commissioning, run by the loop tick by tick: its result, or why
        it did not run or was stopped (the drives at zero either way)."""
        ended: cmd.ExperimentEnded = self._ask(
            lambda cmd_id: cmd.RunExperiment(cmd_id, kind, args), EXPERIMENT_TIMEOUT_S
        )
        return ended

    def _ask(self, make: Callable[[int], cmd.Command], timeout_s: float = ANSWER_TIMEOUT_S) -> Any:
        if self.lost is not None and not self.loop.alive:
            # A lost loop being replaced hears nothing until it is back (on a busy host, more
            # than the answer's timeout): say so at once rather than after it.
            raise NoAnswer(
                f"axis {self.name}: the control loop is being started again ({self.lost}); "
                "ask again once it is back (GET /diagnostics: loop_alive)"
            )
        cmd_id = next(self._ids)
        done = threading.Event()
        box: list[Any] = []
        self._answers[cmd_id] = (done, box)
        try:
            self.loop.send(make(cmd_id))
            deadline = time.monotonic() + timeout_s
            lost = self.lost
            while not done.wait(0.05):
                if self.lost is not None and self.lost != lost:  # the loop died meanwhile
                    raise NoAnswer(f"axis {self.name}: the control loop was lost ({self.lost})")
                if time.monotonic() > deadline:
                    break
            if not box:
                raise NoAnswer(
                    f"axis {self.name}: the control loop did not answer within "
                    f"{timeout_s:g} s" + (f" ({self.lost})" if self.lost else "")
                )
            return box[0]
        finally:
            self._answers.pop(cmd_id, None)

    # --- state ---------------------------------------------------------------------------------
    def state(self) -> StateView:
        """The loop's latest state; while a lost loop is being replaced, its last values in
        fault with the cause (so the state is always there to read)."""
        view = self.shared.read()
        if self.lost is not None and (not self.loop.alive or not view.ready):
            return replace(view, mode=Mode.FAULT, fault=self.lost, target_m=math.nan)
        return view

    # --- events --------------------------------------------------------------------------------
    def _event(self, wall: float, event: object) -> None:
        if isinstance(event, cmd.MoveStarted):
            record = self.moves.get(event.move_id)
            if record is not None:
                record.status = MoveStatus.MOVING
                record.start_m = event.start_m
                record.start_seq = event.start_seq
                record.start_stage_s = event.stage_s
                record.actuated_mono = wall
        elif isinstance(event, cmd.MoveReleased):
            record = self.moves.get(event.move_id)
            if record is not None:
                record.released_mono = event.due_mono
        elif isinstance(event, cmd.MoveEnded):
            record = self.moves.get(event.move_id)
            if record is not None:
                record.status = MoveStatus(event.status)
                record.reason = event.reason
                record.end_seq = event.end_seq
                record.end_stage_s = event.stage_s
                self._on_move_finished(record)
        elif isinstance(event, cmd.Answer | cmd.ExperimentEnded):
            waiter = self._answers.get(event.cmd_id)
            if waiter is not None:
                waiter[1].append(event)
                waiter[0].set()
        elif isinstance(event, Ready):
            self.lost = None
        elif isinstance(event, Stats):
            self.link = event.link
        elif isinstance(event, StallReplay):
            self._on_replay(self.name, event.replay)

    def _lost(self, reason: str) -> None:
        """The loop was killed (dead, hung, e-stop not taken): running moves fail with it."""
        self.lost = reason
        for record in self.moves.recent(MOVES_KEPT):
            if not record.finished:
                record.status = MoveStatus.FAILED
                record.reason = reason
                record.end_seq = self.ring.next_seq
                self._on_move_finished(record)

    def _restart_spec(self, spec: LoopSpec, reason: str) -> LoopSpec:
        """A new loop latched with the cause; a simulated table starts where it was seen."""
        stage = spec.stage
        if stage.simulated:
            true_um = self.ring.last("true_position_um")
            seen_um = true_um if math.isfinite(true_um) else self.ring.last("position_um")
            t_s = self.ring.last("t_s")
            stage = replace(
                stage,
                initial_position_m=seen_um * 1e-6 if math.isfinite(seen_um) else 0.0,
                start_time_s=t_s if math.isfinite(t_s) else 0.0,
            )
        return replace(spec, stage=stage, config=self.config, fault=reason)


@dataclass(slots=True)
class MoveGroup:
    """A coordinated move: one move per axis, all started at the tick due at `start_mono`."""

    move_id: str
    client: str
    start_mono: float
    received_wall: float
    moves: dict[str, MoveRecord]

    @property
    def status(self) -> MoveStatus:
        """queued or moving while any axis is; settled when every axis is; else how the
        first axis that did not settle ended (failed before stopped before superseded)."""
        statuses = {m.status for m in self.moves.values()}
        for status in _GROUP_ORDER:
            if status in statuses:
                return status
        return MoveStatus.SETTLED

    @property
    def finished(self) -> bool:
        return all(m.finished for m in self.moves.values())

    def as_dict(self) -> dict[str, Any]:
        released = [m.released_mono for m in self.moves.values() if math.isfinite(m.released_mono)]
        spread_ms = (
            (max(released) - min(released)) * 1e3 if len(released) == len(self.moves) else None
        )
        # From the common start to the last axis in position to the tolerance, each axis's
        # settle time counted from its own first tick (the same tick, give or take the spread).
        all_settled_s: float | None = None
        if self.status is MoveStatus.SETTLED and spread_ms is not None:
            ends: list[float] = []
            for m in self.moves.values():
                settle = (m.metrics or {}).get("settle_s")
                if settle is None:
                    ends = []
                    break
                ends.append(m.released_mono - self.start_mono + settle)
            all_settled_s = max(ends) if ends else None
        reasons = [f"{name}: {m.reason}" for name, m in self.moves.items() if m.reason]
        return {
            "move_id": self.move_id,
            "status": str(self.status),
            "client": self.client,
            "targets_um": {name: um(m.target_m) for name, m in self.moves.items()},
            "start_spread_ms": spread_ms,
            "all_settled_s": all_settled_s,
            "reason": "; ".join(reasons) or None,
            "axes": {name: m.as_dict() for name, m in self.moves.items()},
        }
