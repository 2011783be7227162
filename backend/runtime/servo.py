"""The servo of one axis: the same code runs the live loop (on a clock, in its own process) and
scenarios (in lockstep over the simulated stage, as fast as the machine allows).

`tick(reading, fresh)` takes one sample and, in order: the stage's fault bits and the safety
checks, the controller, the move's progress and the jog's deadman; then, on the newest reading
of an exchange (`fresh`), it sends the stage its plan (the next command and the predicted ones
after it) and it writes one telemetry sample per reading. `command(c)` acts on one command
between ticks. Time is the stage's own, carried by the readings: nothing here reads a clock,
sleeps, logs, takes a lock or builds a container per tick. (Only in mode `commissioning`, where
an experiment of commissioning drives the stage instead of the controller, does a tick append
its reading to the experiment's record; the fits run in the console's process, not here.)
"""

from __future__ import annotations

import math
from collections.abc import Callable

from backend.control import commissioning as cm
from backend.control.controller import Controller, make_controller
from backend.control.model import NominalModel
from backend.hardware.stage import PERSISTENT, DrivePlan, Stage, StageFault, StageReading
from backend.records import Mode, MoveStatus
from backend.runtime import commands as cmd
from backend.runtime.supervisor import Supervisor
from backend.runtime.telemetry import TelemetryRing

SETTLED_HOLD_S = 0.2  # in position this long and a move counts as finished
JOG_DEADMAN_S = 0.5
RECOVER_SPEED_M_S = 200e-6  # a reset beyond the sensor's range jogs back in this fast
RECOVER_S = 3.0  # and faults if the reading is not back in range this soon
GAP_SLACK_TICKS = 5  # readings missing: that long beyond the horizon
RECOVER_IN_RANGE_TICKS = 5  # readings in range before it halts
IN_POSITION_SLACK = 1 + 1e-6  # "within 10 nm" whatever the float rounding
REPLAN_M = 10e-6  # a rough move this far off its reference after a late host is planned again
_LATCHED = frozenset((Mode.FAULT, Mode.ESTOP))
_CODE = {m: m.code for m in Mode}
_OUT_OF_RANGE = int(StageFault.SENSOR_OUT_OF_RANGE)


def um(metres: float) -> float:
    """Metres as micrometres to the picometre: 100e-6 m reads 100.0 um, not 99.99999999999999."""
    return round(metres * 1e6, 6)


class Servo:
    def __init__(
        self,
        stage: Stage,
        config: cmd.ServoConfig,
        model: NominalModel,
        ring: TelemetryRing | None = None,
        emit: Callable[[cmd.Event], None] | None = None,
        fault: str | None = None,
    ) -> None:
        self.stage = stage
        self.config = config
        self.model = model
        self.tick_s = stage.tick_s
        self.ring = ring if ring is not None else TelemetryRing()
        self._emit = emit or (lambda _event: None)
        self.controller: Controller = make_controller(config.controller, model, self.tick_s)
        self._learned: dict[str, float] = {}  # carried across controller changes
        # On a board with a horizon, readings further apart than it mean the board stopped. A
        # few ticks beyond it: the board says so itself (HORIZON) in the reading at the end of
        # its plan, the better reason (with the gap limit at the horizon the two tied).
        gap_limit = (max(stage.horizon_ticks, 3) + GAP_SLACK_TICKS) * self.tick_s
        self.supervisor = Supervisor(self.tick_s, gap_limit, stage.horizon_ticks)
        self.plan = DrivePlan()
        self._horizon = stage.horizon_ticks
        self.mode = Mode.FAULT if fault else Mode.IDLE
        self._fault: str | None = fault
        self.fault_changed = True  # for the snapshot writer: the text to publish again
        self.target_m = math.nan
        self.position_m = math.nan
        self.current_a = 0.0
        self.time_s = stage.time_s
        self.vcm_voltage_v = 0.0
        self.pzt_voltage_v = 0.0
        self.faults = 0
        self._settle_ticks = round(SETTLED_HOLD_S / self.tick_s)
        self._in_position_ticks = 0
        self._move_id: str | None = None
        self._move_start_m = math.nan
        self._move_start_s = 0.0
        self._jog_velocity = 0.0
        self._jog_deadline_s = math.inf
        self._recovering = False
        self._in_range_ticks = 0
        self._reset_cmd: int | None = None
        self._reset_after_s = 0.0
        self._dropped_seen = stage.pulses_dropped
        self._drives_live = False
        self._catching_up = False
        self._batch = 0  # readings since the last fresh one
        # Commissioning: the experiment driving the stage (mode COMMISSIONING), its command's
        # id, where it started (the soft-limit check) and its drive for the next tick.
        self._experiment: cm.Experiment | None = None
        self._experiment_cmd = 0
        self._experiment_from_m = math.nan
        self._experiment_vcm_v = 0.0
        self._experiment_pulse_v = 0.0

    # --- state for the snapshot --------------------------------------------------------------
    @property
    def fault(self) -> str | None:
        return self._fault

    @fault.setter
    def fault(self, text: str | None) -> None:
        if text != self._fault:
            self._fault = text
            self.fault_changed = True

    def fault_now(self, reason: str) -> None:
        """A fault found outside the tick (the loop's own error): latched unless one is."""
        if not self.mode.latched:
            self._enter_fault(reason)

    @property
    def error_m(self) -> float:
        """Target minus reading; NaN when there is no target or no reading (never against a
        stale target: fault and e-stop drop it)."""
        return self.target_m - self.position_m

    @property
    def in_position(self) -> bool:
        e = self.error_m
        return self.mode == Mode.HOLDING and abs(e) <= self.config.tolerance_m * IN_POSITION_SLACK

    @property
    def move_id(self) -> str | None:
        return self._move_id

    # --- commands ----------------------------------------------------------------------------
    def command(self, c: cmd.Command) -> None:
        mode = self.mode
        if self._experiment is not None and isinstance(c, cmd.Stop | cmd.JogStop | cmd.Estop):
            if not isinstance(c, cmd.Estop):
                self._end_experiment(None, "stop")
                self._stop("stop")  # halt and hold where a slide can come to rest
                return
            self._end_experiment(None, "e-stop")
        if isinstance(c, cmd.Estop):
            self._estop()
        elif isinstance(c, cmd.Stop | cmd.JogStop):
            if mode not in (Mode.IDLE, Mode.FAULT, Mode.ESTOP, Mode.HOLDING) or self._jogging:
                self._stop("stop" if isinstance(c, cmd.Stop) else "jog stopped")
        elif isinstance(c, cmd.Reset):
            self._reset(c.cmd_id)
        elif isinstance(c, cmd.Configure):
            self._configure(c)
        elif isinstance(c, cmd.InjectFault):
            self.stage.inject(c.fault)
        elif isinstance(c, cmd.ClearFaults):
            self.stage.clear_faults()
        elif isinstance(c, cmd.RunExperiment):  # answered in every mode (refused unless at rest)
            self._start_experiment(c)
        elif isinstance(c, cmd.UseModel):
            self._use_model(c)
        elif mode.latched:
            if isinstance(c, cmd.Move):
                self._refuse_move(c.move_id, f"refused: the stage is in {mode} ({self.fault})")
        elif mode is Mode.COMMISSIONING:
            if isinstance(c, cmd.Move):
                self._refuse_move(
                    c.move_id, "refused: commissioning drives the stage; stop it first"
                )
        elif isinstance(c, cmd.Move):
            self._start_move(c)
        elif isinstance(c, cmd.JogVelocity):
            self._jog(c.velocity_m_s)

    @property
    def _jogging(self) -> bool:
        return self._jog_velocity != 0.0

    def _estop(self) -> None:
        self._finish_move(MoveStatus.FAILED, "e-stop")
        self._end_jog()
        self._reset_cmd = None
        self._latch(Mode.ESTOP, "e-stop")

    def _latch(self, mode: Mode, reason: str) -> None:
        self.stage.zero_drives()
        self._drives_live = False
        self.mode = mode
        self.fault = reason
        self.target_m = math.nan

    def _enter_fault(self, reason: str) -> None:
        if self._experiment is not None:
            self._end_experiment(None, reason)
        self._finish_move(MoveStatus.FAILED, reason)
        self._end_jog()
        self._latch(Mode.FAULT, reason)
        self._emit(cmd.Faulted(reason, self.time_s))

    def _reset(self, cmd_id: int) -> None:
        if not self.mode.latched:
            self._emit(cmd.Answer(cmd_id, True, "nothing to reset", self.mode))
            return
        # Acknowledge on the stage now; judge on the first reading taken after that whether the
        # fault is gone (readings already in hand were taken before).
        self.stage.reset_faults()
        self._reset_cmd = cmd_id
        self._reset_after_s = self.stage.time_s

    def _resolve_reset(self, r: StageReading) -> None:
        cmd_id, self._reset_cmd = self._reset_cmd, None
        assert cmd_id is not None
        still = StageFault(r.faults) & (PERSISTENT | StageFault.SIMULATOR)
        if still or (r.faults & ~StageFault.SENSOR_OUT_OF_RANGE):
            remaining = StageFault(r.faults & ~StageFault.SENSOR_OUT_OF_RANGE)
            detail = self.stage.fault_detail()
            why = f"the stage still reports {remaining.describe()}" + (
                f" ({detail})" if detail else ""
            )
            self._emit(cmd.Answer(cmd_id, False, f"reset refused: {why}", self.mode))
            return
        self.supervisor.forget()
        self.fault = None
        self.mode = Mode.IDLE
        self.target_m = math.nan
        self.controller.reset(r.position_m)
        if r.faults & StageFault.SENSOR_OUT_OF_RANGE:
            self._recover(r)
        self._emit(cmd.Answer(cmd_id, True, None, self.mode))

    def _configure(self, c: cmd.Configure) -> None:
        new, old = c.config, self.config
        narrowed = new.soft_min_m > old.soft_min_m or new.soft_max_m < old.soft_max_m
        if narrowed:
            if self._move_id is not None and not new.within(self.target_m):
                self._emit(
                    cmd.Answer(
                        c.cmd_id,
                        False,
                        f"move {self._move_id} to {um(self.target_m)} um is under way and its "
                        f"target lies outside the new soft limits {um(new.soft_min_m)} to "
                        f"{um(new.soft_max_m)} um: stop it first",
                        self.mode,
                    )
                )
                return
            if math.isfinite(self.position_m) and not new.within(self.position_m):
                self._emit(
                    cmd.Answer(
                        c.cmd_id,
                        False,
                        f"the stage is at {um(self.position_m)} um, outside the new soft limits "
                        f"{um(new.soft_min_m)} to {um(new.soft_max_m)} um: move it inside first",
                        self.mode,
                    )
                )
                return
        if new.controller != old.controller:
            at_rest = self.mode in (Mode.IDLE, Mode.HOLDING) or self.mode.latched
            if not at_rest or self._jogging:
                self._emit(
                    cmd.Answer(
                        c.cmd_id,
                        False,
                        f"the controller can change only at rest; the stage is {self.mode}",
                        self.mode,
                    )
                )
                return
            self._rebuild_controller(new.controller, self.model)
        self.config = new
        self._emit(cmd.Answer(c.cmd_id, True, None, self.mode))

    # --- commissioning ------------------------------------------------------------------------
    def _at_rest(self) -> bool:
        return self.mode in (Mode.IDLE, Mode.HOLDING) and not self._jogging

    def _start_experiment(self, c: cmd.RunExperiment) -> None:
        why = None
        if not self._at_rest():
            why = f"an experiment starts only at rest; the stage is {self.mode}"
        elif not math.isfinite(self.position_m):
            why = "no position reading"
        else:
            cfg = self.config
            why = cm.lacks_room(c.kind, c.args, self.position_m, cfg.soft_min_m, cfg.soft_max_m)
        if why is None:
            try:
                experiment = cm.experiment(c.kind, self.model, self.tick_s, c.args)
                vcm_v, pulse_v = next(experiment)
            except (ValueError, IndexError) as exc:
                why = f"experiment {c.kind!r} {c.args}: {exc}"
        if why is not None:
            self._emit(cmd.ExperimentEnded(c.cmd_id, None, why, self.time_s))
            return
        self._experiment = experiment
        self._experiment_cmd = c.cmd_id
        self._experiment_from_m = self.position_m
        self._experiment_vcm_v, self._experiment_pulse_v = vcm_v, pulse_v
        self.target_m = math.nan
        self.mode = Mode.COMMISSIONING
        self._drives_live = True

    def _experiment_tick(self, r: StageReading) -> None:
        """Every reading goes to the experiment (a late host's too: the board played the
        plan); the soft limits are checked on each."""
        experiment = self._experiment
        assert experiment is not None
        cfg = self.config
        why = cm.beyond(r.position_m, self._experiment_from_m, cfg.soft_min_m, cfg.soft_max_m)
        if why is not None:
            # Braked, not let go: a table sliding at the margin coasted on past the soft limit
            # (to the sensor's end) on friction alone.
            self._end_experiment(None, why)
            if math.isfinite(r.position_m):
                self._stop(why)
            return
        try:
            vcm_v, pulse_v = experiment.send(r)
        except StopIteration as done:
            self._end_experiment(done.value, None)
            return
        except cm.CommissioningError as exc:
            self._end_experiment(None, str(exc))
            return
        self._experiment_vcm_v = vcm_v
        if pulse_v > 0.0:  # kept until a plan carries it: readings come in batches from a board
            self._experiment_pulse_v = pulse_v

    def _end_experiment(self, result: dict[str, object] | None, stopped: str | None) -> None:
        """Drives to zero; the result (or why it stopped) to the console."""
        experiment, self._experiment = self._experiment, None
        if experiment is not None and result is None:
            experiment.close()
        self.stage.zero_drives()
        self._drives_live = False
        self._experiment_vcm_v = self._experiment_pulse_v = 0.0
        self.mode = Mode.IDLE
        self.controller.reset(self.position_m)
        self._emit(cmd.ExperimentEnded(self._experiment_cmd, result, stopped, self.time_s))

    def _use_model(self, c: cmd.UseModel) -> None:
        if not self._at_rest() and not self.mode.latched:
            reason = f"the model can change only at rest; the stage is {self.mode}"
            self._emit(cmd.Answer(c.cmd_id, False, reason, self.mode))
            return
        self._rebuild_controller(self.config.controller, c.model)
        self._emit(cmd.Answer(c.cmd_id, True, None, self.mode))

    def _rebuild_controller(self, name: str, model: NominalModel) -> None:
        """A controller of this name on this model, at rest. What the old one learned about
        this stage goes on with the new one (a PID in between learns nothing and keeps what was
        learned before it); a held target stays held."""
        self._learned.update(self.controller.learned())
        self.model = model
        self.controller = make_controller(name, model, self.tick_s)
        self.controller.adopt(self._learned)
        self.controller.reset(self.position_m)
        if self.mode == Mode.HOLDING:
            self.controller.set_target(self.target_m, self.position_m, self.current_a)

    def _refuse_move(self, move_id: str, reason: str) -> None:
        self._emit(
            cmd.MoveEnded(move_id, MoveStatus.FAILED, reason, self.ring.next_seq, self.time_s)
        )

    def _start_move(self, c: cmd.Move) -> None:
        if not self.config.within(c.target_m):
            cfg = self.config
            self._refuse_move(
                c.move_id,
                f"target {um(c.target_m)} um outside the soft limits "
                f"{um(cfg.soft_min_m)} to {um(cfg.soft_max_m)} um",
            )
            return
        if not math.isfinite(self.position_m):
            self._refuse_move(c.move_id, "no position reading")
            return
        self._finish_move(MoveStatus.SUPERSEDED, f"superseded by move {c.move_id}")
        self._end_jog()
        self._move_id = c.move_id
        self._move_start_m = self.position_m
        self._move_start_s = self.time_s
        self._in_position_ticks = 0
        self.target_m = c.target_m
        ctrl = self.controller
        if self.mode == Mode.IDLE:
            ctrl.reset(self.position_m)
        ctrl.set_target(c.target_m, self.position_m, self.current_a)
        self.mode = ctrl.mode
        self._drives_live = True
        self._emit(cmd.MoveStarted(c.move_id, self.position_m, self.ring.next_seq, self.time_s))

    def _jog(self, velocity_m_s: float) -> None:
        if velocity_m_s == 0.0:
            self._stop("jog stopped")
            return
        if self._jogging and velocity_m_s == self._jog_velocity:
            self._jog_deadline_s = self.time_s + JOG_DEADMAN_S
            return
        self._finish_move(MoveStatus.SUPERSEDED, "continuous jog")
        self._jog_velocity = velocity_m_s
        self._jog_deadline_s = self.time_s + JOG_DEADMAN_S
        self._recovering = False
        if self.mode == Mode.IDLE:
            self.controller.reset(self.position_m)
        self.controller.jog(velocity_m_s, self.position_m, self.current_a)
        self.mode = Mode.JOGGING
        self._drives_live = True

    def _recover(self, r: StageReading) -> None:
        """The table rests beyond the sensor's range (the reading is pinned at an end): jog
        slowly back toward the middle, then halt inside the soft limits."""
        cfg = self.config
        inward = -1.0 if r.position_m > 0.5 * (cfg.soft_min_m + cfg.soft_max_m) else 1.0
        velocity = inward * RECOVER_SPEED_M_S
        self._jog_velocity = velocity
        self._jog_deadline_s = r.time_s + RECOVER_S
        self._recovering = True
        self._in_range_ticks = 0
        self.controller.jog(velocity, r.position_m, r.coil_current_a)
        self.mode = Mode.JOGGING
        self._drives_live = True

    def _end_jog(self) -> None:
        self._jog_velocity = 0.0
        self._jog_deadline_s = math.inf
        self._recovering = False

    def _stop(self, reason: str) -> None:
        """Halt and hold: come to rest where the table can stop, within the soft limits."""
        self._finish_move(MoveStatus.STOPPED, reason)
        self._end_jog()
        if not math.isfinite(self.position_m):
            return
        ctrl = self.controller
        cfg = self.config
        point = min(max(ctrl.halt_point(self.position_m), cfg.soft_min_m), cfg.soft_max_m)
        if self.mode == Mode.IDLE:
            ctrl.reset(self.position_m)
        ctrl.set_target(point, self.position_m, self.current_a, halt=True)
        self.target_m = point
        self.mode = Mode.STOPPING
        self._drives_live = True

    def _finish_move(self, status: MoveStatus, reason: str | None = None) -> None:
        move_id = self._move_id
        if move_id is None:
            return
        self._move_id = None
        self._emit(cmd.MoveEnded(move_id, status, reason, self.ring.next_seq, self.time_s))

    # --- the tick ----------------------------------------------------------------------------
    def observe(self, r: StageReading) -> None:
        """Take a reading as the latest without acting on it (the one before the first tick)."""
        self.time_s = r.time_s
        self.position_m = r.position_m
        self.current_a = r.coil_current_a
        self.vcm_voltage_v = r.vcm_voltage_v
        self.pzt_voltage_v = r.pzt_voltage_v
        self.faults = r.faults

    def tick(self, r: StageReading, fresh: bool = True) -> None:
        """One sample of the stage. `fresh`: the newest reading of this exchange (the commands
        of older ones were played from the last plan already)."""
        self.time_s = r.time_s
        self.position_m = r.position_m
        self.current_a = r.coil_current_a
        self.vcm_voltage_v = r.vcm_voltage_v
        self.pzt_voltage_v = r.pzt_voltage_v
        faults = self.faults = r.faults
        self._batch += 1
        if not fresh:
            self._catching_up = True
        if self._reset_cmd is not None and r.time_s > self._reset_after_s:
            self._resolve_reset(r)
        if self._recovering:
            faults &= ~_OUT_OF_RANGE  # that is what the recovery is for
        if faults and self.mode not in _LATCHED:
            detail = self.stage.fault_detail()
            reason = f"stage fault: {StageFault(faults).describe()}"
            self._enter_fault(f"{reason} ({detail})" if detail else reason)
        mode = self.mode
        active = mode is not Mode.IDLE and mode not in _LATCHED
        supervisor = self.supervisor
        problem = supervisor.check_reading(r, self.config, active)
        if fresh:
            batch, self._batch = self._batch, 0
            if batch > 1 or supervisor.late_streak:
                problem = supervisor.check_batch(batch, active) or problem
        if problem is not None and active:
            self._enter_fault(problem)
        ctrl = self.controller
        if self._experiment is not None:
            self._experiment_tick(r)
        elif self._drives_live:
            if self.stage.pulses_dropped != self._dropped_seen:
                self._dropped_seen = self.stage.pulses_dropped
                ctrl.cancel_pulse()
            if fresh and self._catching_up:
                ctrl.resync(r.coil_current_a)  # the board drove from the plan meanwhile
                if abs(ctrl.reference_m - r.position_m) > REPLAN_M:
                    ctrl.replan(r.position_m, r.coil_current_a)  # the reference ran on alone
            ctrl.tick(r.position_m, r.coil_current_a)
            if ctrl.pulse_amplitude_v > 0.0 and not fresh:
                ctrl.cancel_pulse()  # decided on a reading whose moment has passed
            self._supervise(r, fresh)
        if fresh:
            self._catching_up = False
            self._send()
        controlled = self._drives_live
        target = self.target_m
        if math.isnan(target):  # no target: the reading instead
            target = r.position_m
        self.ring.append(
            r.time_s,
            target * 1e6,
            r.position_m * 1e6,
            r.true_position_m * 1e6,
            r.vcm_voltage_v,
            r.pzt_voltage_v,
            r.coil_current_a,
            _CODE[self.mode],
            ctrl.u_eq_v if controlled else 0.0,
            ctrl.delta_u_v if controlled else 0.0,
        )

    def resend(self) -> None:
        """An exchange brought no new reading: send the plan in hand again."""
        self.stage.send(self.plan)

    def _send(self) -> None:
        plan = self.plan
        count = self._horizon
        if not self._drives_live:
            plan.zero(count)
            self.stage.send(plan)
            return
        if self._experiment is not None:
            # The experiment's drive for the next ticks the plan normally covers before the
            # next one arrives (a board plays it a tick or two late); beyond, blind, zeros.
            # With zeros from the second tick on, a board applied two thirds of the coil
            # steps' voltage, and its coil read 5.4 ohm for 3.66.
            plan.zero(count)
            plan.vcm_v[: min(cm.HOLD_TICKS, count)] = self._experiment_vcm_v
            plan.pulse_amplitude_v = self._experiment_pulse_v
            plan.pulse_width_s = cm.PULSE_WIDTH_S
            self.stage.send(plan)
            plan.pulse_amplitude_v = self._experiment_pulse_v = 0.0
            return
        ctrl = self.controller
        ctrl.predict(plan.vcm_v, count)
        plan.count = count
        plan.pulse_amplitude_v = ctrl.pulse_amplitude_v
        plan.pulse_width_s = ctrl.pulse_width_s
        self.stage.send(plan)
        plan.pulse_amplitude_v = 0.0  # a pulse goes out once: a resent plan carries none

    def _supervise(self, r: StageReading, fresh: bool) -> None:
        """Mode, move progress, jog deadman and the motion checks, after the controller. The
        following error is not judged on readings of ticks nobody steered (the console late,
        the board on its plan): the move is planned again from the first fresh one."""
        ctrl = self.controller
        cfg = self.config
        position = r.position_m
        problem = Supervisor.check_motion(
            ctrl,
            position,
            cfg,
            self._move_start_m,
            r.time_s - self._move_start_s,
            self._move_id,
            following=fresh,
        )
        if problem is not None:
            self._enter_fault(problem)
            return
        if self._recovering:
            in_range = not r.faults & StageFault.SENSOR_OUT_OF_RANGE
            self._in_range_ticks = self._in_range_ticks + 1 if in_range else 0
            if self._in_range_ticks >= RECOVER_IN_RANGE_TICKS:
                self._stop("back in the sensor's range")
            elif r.time_s > self._jog_deadline_s:
                self._enter_fault(
                    f"recovery failed: still beyond the sensor's range after {RECOVER_S:g} s"
                )
            return
        if self._jogging:
            self.target_m = ctrl.reference_m
            if r.time_s > self._jog_deadline_s:
                self._stop(f"continuous jog not renewed within {JOG_DEADMAN_S:g} s")
            elif not cfg.soft_min_m <= ctrl.stop_point() <= cfg.soft_max_m:
                self._stop("continuous jog reached a soft limit")
            return
        if self.mode == Mode.STOPPING:
            if ctrl.mode == Mode.HOLDING:
                self.mode = Mode.HOLDING
        elif ctrl.mode in (Mode.ROUGH, Mode.PRECISION, Mode.HOLDING):
            self.mode = ctrl.mode
        if self._move_id is None:
            return
        within = abs(self.target_m - position) <= cfg.tolerance_m * IN_POSITION_SLACK
        self._in_position_ticks = self._in_position_ticks + 1 if within else 0
        if self._in_position_ticks >= self._settle_ticks:
            self._finish_move(MoveStatus.SETTLED)
