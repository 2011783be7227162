"""A stage advanced one tick per step in simulated time, as fast as the machine allows: where
commissioning's experiments and validation moves run on a simulated stage (`bench commission`,
`piezo-console commission`), and where tuning scores a controller's gains.

The live counterpart, the experiments run through an axis's control loop, is
backend.runtime.live_commission.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from backend.control import commissioning as cm
from backend.control.model import NominalModel
from backend.hardware.stage import TICK_S, DrivePlan, Stage, StageFault
from backend.records import MoveStatus
from backend.runtime import commands as cmd
from backend.runtime.servo import Servo
from backend.runtime.telemetry import TelemetryRing


class CommissioningStopped(cm.CommissioningError):
    """Stopped (by the operator, a fault, a soft limit) with the drives at zero."""


class LockstepBench:
    """A stage advanced one tick per step, as fast as the machine allows."""

    def __init__(
        self,
        stage: Stage,
        config: cmd.ServoConfig,
        model: NominalModel,
        stop: Callable[[], str | None] | None = None,
    ) -> None:
        self.stage = stage
        self.config = config
        self.model = model
        self.stop = stop or (lambda: None)
        self.ticks = 0
        self._started_m = math.nan
        self._plan = DrivePlan(stage.horizon_ticks)
        self._pulse_id = 0
        n = stage.collect()
        self.reading = stage.readings[max(n, 1) - 1]

    @property
    def position_m(self) -> float:
        return self.reading.position_m

    @property
    def stage_time_s(self) -> float:
        return self.ticks * TICK_S

    @property
    def tick_s(self) -> float:
        return self.stage.tick_s

    def _step(self, vcm_v: float, pulse_v: float) -> None:
        plan = self._plan
        plan.count = 1
        plan.vcm_v[0] = vcm_v
        plan.pulse_amplitude_v = pulse_v
        plan.pulse_width_s = cm.PULSE_WIDTH_S
        if pulse_v > 0.0:
            self._pulse_id += 1
            plan.pulse_id = self._pulse_id
        self.stage.send(plan)
        self._advance()

    def _advance(self) -> None:
        """One tick of the stage, and its newest reading."""
        self.stage.advance()
        n = self.stage.collect()
        if n:
            self.reading = self.stage.readings[n - 1]
        self.ticks += 1

    def _check(self, name: str) -> None:
        r = self.reading
        why = self.stop()
        if not why and r.faults:
            why = f"stage fault: {StageFault(r.faults).describe()}"
        cfg = self.config
        if not why:
            why = cm.beyond(r.position_m, self._started_m, cfg.soft_min_m, cfg.soft_max_m)
        if why:
            self.stage.zero_drives()
            raise CommissioningStopped(f"commissioning stopped in {name}: {why}")

    def run(self, name: str, kind: str, args: tuple[float, ...] = ()) -> dict[str, Any]:
        cfg = self.config
        x = self.reading.position_m
        why = cm.lacks_room(kind, args, x, cfg.soft_min_m, cfg.soft_max_m)
        if why:
            raise CommissioningStopped(f"commissioning stopped in {name}: {why}")
        experiment = cm.experiment(kind, self.model, self.stage.tick_s, args)
        self._started_m = x
        try:
            drive = next(experiment)
            while True:
                self._step(*drive)
                self._check(name)
                drive = experiment.send(self.reading)
        except StopIteration as done:
            result: dict[str, Any] = done.value
            return result
        finally:
            self.stage.zero_drives()

    def note(self, step: str) -> None:
        pass

    def moves(self, model: NominalModel, targets_m: list[float], window_s: float) -> list[float]:
        ring = TelemetryRing(1 << 14)
        events: list[cmd.Event] = []
        servo = Servo(self.stage, self.config, model, ring, events.append)
        servo.observe(self.reading)
        times = []
        for j, target in enumerate(targets_m):
            events.clear()
            servo.command(cmd.Move(f"validate-{j}", target))
            took = 2.0 * window_s
            for k in range(round(window_s / TICK_S)):
                self._servo_tick(servo)
                ended = [e for e in events if isinstance(e, cmd.MoveEnded)]
                if ended:
                    if ended[0].status is MoveStatus.SETTLED:
                        took = (k + 1) * TICK_S
                    break
            times.append(took)
        self.stage.zero_drives()
        return times

    def _servo_tick(self, servo: Servo) -> None:
        servo.tick(self.reading)
        self._advance()
        why = self.stop()
        if why:
            self.stage.zero_drives()
            raise CommissioningStopped(f"commissioning stopped in validation: {why}")
