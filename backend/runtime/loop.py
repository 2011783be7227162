"""The control loop: its own thread, 1 ms ticks on absolute deadlines, in stage time.

With a simulated stage, stage time follows the wall clock: each tick is due at start + k * 1 ms;
after a late wake-up the loop runs the missed ticks back to back (catching up in stage time),
counts the overrun and reports the lag. Commands arrive through a thread-safe inbox; the loop is
the only code that touches the stage and the controller.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from backend.control.switching import SwitchingController
from backend.control.tunings import SWITCHING_TUNINGS
from backend.hardware.stage import Stage, StageFault, StageReading
from backend.runtime import commands as cmd
from backend.runtime.telemetry import MODE_INDEX, TelemetryRing

DT_S = 1e-3
SETTLED_HOLD_TICKS = 200  # in position this long (ms) and a move counts as finished
JOG_DEADMAN_S = 0.5
MAX_SAMPLE_GAP_S = 3e-3  # a realtime stage: longer between two readings and the loop faults
RECOVER_SPEED_M_S = 200e-6  # a reset beyond the sensor's range jogs back in this fast
RECOVER_S = 3.0  # and faults if the reading is not back in range this soon (wall time)
RECOVER_IN_RANGE_TICKS = 5  # readings in range before it halts
STUCK_TRAVEL_M = 5e-6  # a following-error fault after less travel than this: the table is stuck
LAG_HISTORY = 1 << 16


def _um(metres: float) -> float:
    """Metres as micrometres to the picometre: 100e-6 m reads 100.0 um, not 99.99999999999999."""
    return round(metres * 1e6, 6)


@dataclass(slots=True)
class LoopConfig:
    soft_min_m: float
    soft_max_m: float
    tolerance_m: float = 10e-9
    move_timeout_s: float = 5.0
    following_error_m: float = 200e-6
    controller: str = "hybrid"
    # The largest change of the sensor's 1 ms slope the table can make: full VCM force and a
    # 150 V PZT impact stay well below it; a noisy or spiking sensor goes above.
    sensor_jump_m: float = 20e-6


@dataclass(frozen=True, slots=True)
class StateSnapshot:
    mode: str
    position_um: float
    target_um: float
    error_nm: float
    in_position: bool
    vcm_voltage_v: float
    pzt_voltage_v: float
    coil_current_a: float
    fault: str | None
    time_s: float
    pulses: int
    seq: int
    lag_ms: float
    overruns: int


@dataclass(slots=True)
class MoveRecord:
    move_id: str
    target_m: float
    client: str
    received_wall: float
    status: str = "queued"  # queued, moving, settled, superseded, stopped, failed
    start_m: float = math.nan
    start_seq: int = -1
    end_seq: int = -1
    start_stage_s: float = math.nan
    actuated_wall: float = math.nan
    reason: str | None = None
    metrics: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        latency = self.actuated_wall - self.received_wall
        return {
            "move_id": self.move_id,
            "status": self.status,
            "target_um": _um(self.target_m),
            "start_um": None if math.isnan(self.start_m) else _um(self.start_m),
            "client": self.client,
            "reason": self.reason,
            "command_latency_ms": None if math.isnan(latency) else latency * 1e3,
            "metrics": self.metrics,
        }


@dataclass(slots=True)
class _Jog:
    velocity_m_s: float
    deadline_wall: float
    recovering: bool = False  # the loop's own jog back into the sensor's range after a reset
    in_range_ticks: int = 0


@dataclass
class LoopStats:
    lags_s: np.ndarray = field(default_factory=lambda: np.zeros(LAG_HISTORY))
    count: int = 0
    overruns: int = 0

    def add(self, lag_s: float) -> None:
        self.lags_s[self.count % LAG_HISTORY] = lag_s
        self.count += 1

    def recent(self) -> np.ndarray:
        n = min(self.count, LAG_HISTORY)
        return self.lags_s[:n].copy()


class ControlLoop:
    def __init__(
        self,
        stage: Stage,
        config: LoopConfig,
        ring: TelemetryRing | None = None,
        on_move_finished: Callable[[MoveRecord], None] | None = None,
    ) -> None:
        self.stage = stage
        self.config = config
        self.ring = ring or TelemetryRing()
        self.stats = LoopStats()
        self._inbox: queue.SimpleQueue[cmd.Command] = queue.SimpleQueue()
        self._controller = SwitchingController(SWITCHING_TUNINGS[config.controller])
        self._mode = "idle"
        self._fault: str | None = None
        self._move: MoveRecord | None = None
        self._moves: dict[str, MoveRecord] = {}
        self._moves_lock = threading.Lock()
        self._jog: _Jog | None = None
        self._in_position_ticks = 0
        self._target_m = math.nan
        self._x1 = self._x2 = math.nan  # the two previous position readings
        self._prev_time_s = math.inf  # the previous reading's stage time
        self._prev_gap_s = math.nan  # and the interval before it
        self._realtime = stage.realtime
        self._on_move_finished = on_move_finished
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._started = threading.Event()
        self._last_reading = stage.read()
        self.snapshot = self._make_snapshot(0.0)
        self.error: BaseException | None = None

    # --- thread control -------------------------------------------------------------------
    def start(self) -> None:
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()
        self._started.wait(5.0)

    def stop(self) -> None:
        """Stop the thread and leave the stage with both drives at zero."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(5.0)
        self.stage.zero_drives()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def submit(self, command: cmd.Command) -> None:
        self._inbox.put(command)

    def register_move(self, record: MoveRecord) -> None:
        with self._moves_lock:
            self._moves[record.move_id] = record

    def move(self, move_id: str) -> MoveRecord | None:
        with self._moves_lock:
            return self._moves.get(move_id)

    def update_config(self, **changes: Any) -> LoopConfig:
        """Replace the config as a whole (the loop reads one object per tick)."""
        self.config = replace(self.config, **changes)
        return self.config

    # --- the loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        realtime = self.stage.realtime
        t0 = time.perf_counter()
        k = 0
        self._started.set()
        try:
            while self._running.is_set():
                due = t0 + k * DT_S
                now = time.perf_counter()
                if not realtime and now < due:
                    time.sleep(due - now)
                    now = time.perf_counter()
                lag = now - due
                self.stats.add(lag)
                if lag > DT_S:
                    self.stats.overruns += 1
                self._tick(now, lag)
                k += 1
        except BaseException as exc:  # a crashed loop must leave the stage safe
            self.error = exc
            self.stage.zero_drives()
            self._mode = "fault"
            self._fault = f"control loop stopped: {exc!r}"
            self.snapshot = self._make_snapshot(0.0)
            raise

    def _tick(self, wall: float, lag_s: float) -> None:
        while True:
            try:
                self._handle(self._inbox.get_nowait(), wall)
            except queue.Empty:
                break
        stage = self.stage
        reading = stage.read()
        self._last_reading = reading
        ctrl = self._controller
        mode = self._mode
        faults = reading.faults
        if self._jog is not None and self._jog.recovering:
            faults &= ~StageFault.SENSOR_OUT_OF_RANGE  # that is what the recovery is for
        if faults and mode not in ("fault", "estop"):
            detail = stage.fault_detail()
            reason = f"stage fault: {faults.describe()}"
            self._enter_fault(f"{reason} ({detail})" if detail else reason)
            mode = self._mode
        # On a board with its own clock the controller's 1 ms steps hold only if every tick
        # keeps up; a gap means the drives ran unattended for it. Fault rather than steer blind.
        gap = reading.time_s - self._prev_time_s
        self._prev_time_s = reading.time_s
        if self._realtime and gap > MAX_SAMPLE_GAP_S and mode not in ("fault", "estop", "idle"):
            self._enter_fault(
                f"control loop fell behind the stage: {gap * 1e3:.1f} ms between samples "
                f"(limit {MAX_SAMPLE_GAP_S * 1e3:g} ms; use a lockstep stage on a busy machine)"
            )
            mode = self._mode
        # The change of slope between the last two sample intervals, scaled to 1 ms steps (the
        # second difference when samples are 1 ms apart, as they are but on a realtime board
        # that was ticked late). NaN, so no alarm, until three readings are in.
        x0, x1, x2 = reading.position_m, self._x1, self._x2
        self._x1, self._x2 = x0, x1
        dt01, dt12 = gap, self._prev_gap_s
        self._prev_gap_s = gap
        jump = abs((x0 - x1) / dt01 - (x1 - x2) / dt12) * DT_S if dt01 > 0.0 < dt12 else 0.0
        if jump > self.config.sensor_jump_m and mode not in ("fault", "estop"):
            self._enter_fault(
                f"sensor implausible: its reading jumped {jump * 1e6:.1f} um in 1 ms "
                f"(limit {self.config.sensor_jump_m * 1e6:g} um)"
            )
            mode = self._mode
        if mode in ("fault", "estop", "idle"):
            stage.zero_drives()
        else:
            ctrl.tick(reading.position_m, reading.coil_current_a)
            stage.set_vcm_voltage(ctrl.vcm_voltage_v)
            if ctrl.pulse_amplitude_v > 0.0 and not stage.pulse_active:
                stage.fire_pzt_pulse(ctrl.pulse_amplitude_v, ctrl.pulse_width_s)
            self._supervise(reading.position_m, wall)
        mode = self._mode
        true_m = stage.true_position_m()
        target = self._target_m if not math.isnan(self._target_m) else reading.position_m
        controlled = mode not in ("fault", "estop", "idle")
        self.ring.append(
            reading.time_s,
            reading.position_m * 1e6,
            target * 1e6,
            (true_m if true_m is not None else math.nan) * 1e6,
            stage.vcm_voltage_v,
            stage.pzt_voltage_v,
            reading.coil_current_a,
            ctrl.u_eq_v if controlled else 0.0,
            ctrl.delta_u_v if controlled else 0.0,
            MODE_INDEX[mode],
        )
        self.snapshot = self._make_snapshot(lag_s)
        # A simulation advances its physics; a device waits for (or exchanges with) its board.
        stage.advance(DT_S)

    def _supervise(self, position_m: float, wall: float) -> None:
        """Mode, move progress, jog deadman and the safety checks, after the controller's tick."""
        ctrl = self._controller
        cfg = self.config
        if ctrl.stalled:
            self._enter_fault(
                f"table stuck: no motion at {ctrl.breakaway_force_n:.1f} N of thrust, "
                "twice the static friction expected"
            )
            return
        jog = self._jog
        if jog is not None and jog.recovering:
            in_range = not self._last_reading.faults & StageFault.SENSOR_OUT_OF_RANGE
            jog.in_range_ticks = jog.in_range_ticks + 1 if in_range else 0
            if jog.in_range_ticks >= RECOVER_IN_RANGE_TICKS:
                self._stop("back in the sensor's range")
            elif wall > jog.deadline_wall:
                self._enter_fault(
                    f"recovery failed: still beyond the sensor's range after {RECOVER_S:g} s"
                )
            return
        if jog is not None:
            self._target_m = ctrl.reference_m
            beyond = ctrl.stop_point()
            if wall > jog.deadline_wall:
                self._stop("continuous jog not renewed within 0.5 s")
            elif not cfg.soft_min_m <= beyond <= cfg.soft_max_m:
                self._stop("continuous jog reached a soft limit")
            return
        if self._mode == "stopping":
            if ctrl.mode == "holding":
                self._mode = "holding"
        elif ctrl.mode in ("rough", "precision", "holding"):
            self._mode = ctrl.mode
        if ctrl.mode == "rough" and abs(ctrl.reference_m - position_m) > cfg.following_error_m:
            limit = f"following error above {cfg.following_error_m * 1e6:g} um"
            move = self._move
            moved_m = abs(position_m - move.start_m) if move is not None else math.inf
            if moved_m < STUCK_TRAVEL_M:
                self._enter_fault(
                    f"table stuck: no motion ({moved_m * 1e6:.2f} um since the move began), {limit}"
                )
            else:
                self._enter_fault(limit)
            return
        move = self._move
        if move is None:
            return
        if math.isnan(move.actuated_wall):
            move.actuated_wall = wall
        in_position = abs(move.target_m - position_m) <= cfg.tolerance_m * (1 + 1e-6)
        self._in_position_ticks = self._in_position_ticks + 1 if in_position else 0
        if self._in_position_ticks >= SETTLED_HOLD_TICKS:
            self._finish_move("settled")
        elif self.stage.time_s - move.start_stage_s > cfg.move_timeout_s:
            self._enter_fault(f"move {move.move_id} did not finish within {cfg.move_timeout_s:g} s")

    # --- commands --------------------------------------------------------------------------
    def _handle(self, c: cmd.Command, wall: float) -> None:
        reading = self._last_reading
        if isinstance(c, cmd.Estop):
            self._finish_move("failed", "e-stop")
            self._jog = None
            self._mode = "estop"
            self._fault = "e-stop"
            self.stage.zero_drives()
        elif isinstance(c, cmd.Reset):
            if self._mode in ("fault", "estop"):
                self.stage.reset_faults()
                self._x1 = self._x2 = math.nan
                self._fault = None
                self._mode = "idle"
                self._target_m = math.nan
                self._controller.reset(reading.position_m)
                if reading.faults == StageFault.SENSOR_OUT_OF_RANGE:
                    self._recover(reading, wall)
        elif self._mode in ("fault", "estop"):
            if isinstance(c, cmd.Move):
                self._reject_move(c.move_id, f"refused: stage in {self._mode}")
        elif isinstance(c, cmd.Move):
            self._start_move(c, wall)
        elif isinstance(c, cmd.JogVelocity):
            if c.velocity_m_s == 0.0:
                self._stop("jog stopped")
            elif self._jog is not None and self._jog.velocity_m_s == c.velocity_m_s:
                self._jog.deadline_wall = wall + JOG_DEADMAN_S
            else:
                self._finish_move("superseded", "continuous jog")
                self._jog = _Jog(c.velocity_m_s, wall + JOG_DEADMAN_S)
                self._controller.jog(c.velocity_m_s, reading.position_m, reading.coil_current_a)
                self._mode = "jogging"
        elif isinstance(c, (cmd.JogStop, cmd.Stop)):
            if self._mode != "idle":
                self._stop("stop")
        elif isinstance(c, cmd.SetController):
            if self._mode in ("idle", "holding"):
                self._controller = SwitchingController(SWITCHING_TUNINGS[c.name])
                self._controller.reset(reading.position_m)
                if self._mode == "holding":
                    self._controller.set_target(
                        self._target_m, reading.position_m, reading.coil_current_a
                    )
        elif isinstance(c, cmd.InjectFault):
            inject = getattr(self.stage, "inject", None)
            if inject is not None:
                inject(c.fault)

    def _recover(self, reading: StageReading, wall: float) -> None:
        """The table rests beyond the sensor's range (the reading is pinned at an end): jog
        slowly back toward the middle, then halt inside the soft limits."""
        cfg = self.config
        inward = -1.0 if reading.position_m > 0.5 * (cfg.soft_min_m + cfg.soft_max_m) else 1.0
        velocity = inward * RECOVER_SPEED_M_S
        self._jog = _Jog(velocity, wall + RECOVER_S, recovering=True)
        self._controller.jog(velocity, reading.position_m, reading.coil_current_a)
        self._mode = "jogging"

    def _start_move(self, c: cmd.Move, wall: float) -> None:
        reading = self._last_reading
        self._finish_move("superseded", f"superseded by move {c.move_id}")
        record = self.move(c.move_id)
        if record is None:
            return
        self._jog = None
        record.status = "moving"
        record.start_m = reading.position_m
        record.start_seq = self.ring.next_seq
        record.start_stage_s = self.stage.time_s
        self._move = record
        self._in_position_ticks = 0
        self._target_m = c.target_m
        ctrl = self._controller
        if self._mode == "idle":
            ctrl.reset(reading.position_m)
        ctrl.set_target(c.target_m, reading.position_m, reading.coil_current_a)
        self._mode = ctrl.mode

    def _reject_move(self, move_id: str, reason: str) -> None:
        record = self.move(move_id)
        if record is not None:
            record.status = "failed"
            record.reason = reason

    def _finish_move(self, status: str, reason: str | None = None) -> None:
        move = self._move
        if move is None:
            return
        move.status = status
        move.reason = reason
        move.end_seq = self.ring.next_seq
        self._move = None
        if self._on_move_finished is not None:
            self._on_move_finished(move)

    def _stop(self, reason: str) -> None:
        """Halt and hold: come to rest where the table can stop, within the soft limits."""
        self._finish_move("stopped", reason)
        self._jog = None
        ctrl = self._controller
        cfg = self.config
        reading = self._last_reading
        point = min(max(ctrl.halt_point(reading.position_m), cfg.soft_min_m), cfg.soft_max_m)
        ctrl.set_target(point, reading.position_m, reading.coil_current_a)
        self._target_m = point
        self._mode = "stopping"

    def _enter_fault(self, reason: str) -> None:
        self.stage.zero_drives()
        self._finish_move("failed", reason)
        self._jog = None
        self._mode = "fault"
        self._fault = reason

    # --- state -----------------------------------------------------------------------------
    def _make_snapshot(self, lag_s: float) -> StateSnapshot:
        r = self._last_reading
        target = self._target_m
        error = (target - r.position_m) if not math.isnan(target) else 0.0
        position_um = _um(r.position_m)
        ok = not math.isnan(target) and abs(error) <= self.config.tolerance_m * (1 + 1e-6)
        return StateSnapshot(
            mode=self._mode,
            position_um=position_um if math.isfinite(position_um) else math.nan,
            target_um=_um(target),
            error_nm=round(error * 1e9, 3),
            in_position=ok and self._mode == "holding",
            vcm_voltage_v=self.stage.vcm_voltage_v,
            pzt_voltage_v=self.stage.pzt_voltage_v,
            coil_current_a=r.coil_current_a,
            fault=self._fault,
            time_s=r.time_s,
            pulses=self._controller.pulses,
            seq=self.ring.next_seq,
            lag_ms=lag_s * 1e3,
            overruns=self.stats.overruns,
        )


__all__ = ["ControlLoop", "LoopConfig", "MoveRecord", "StageFault", "StateSnapshot"]
