"""The console as a service: its axes (each with its loop process), the recorder, the audit log
and the control lease. The API validates requests and calls it; it checks limits and state and
hands commands to the axes, so no request waits for a control loop (except a reset or a
configuration, which need the loop's answer).
"""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from backend.control.tunings import CONTROLLER_NAMES
from backend.records import Mode
from backend.runtime import audit
from backend.runtime.audit import AuditLog
from backend.runtime.axis import Axis, MoveGroup, MoveRecord, MoveRegistry, NoAnswer
from backend.runtime.commands import JOG_SPEED_UM_S, SETTING_LIMITS
from backend.runtime.console_config import AxisSpec
from backend.runtime.lease import Caller, ControlLease, Refused
from backend.runtime.live_commission import CommissionJob
from backend.runtime.loopproc import LoopStartError
from backend.runtime.recorder import Recorder, Retention
from backend.runtime.servo import um
from backend.runtime.store import StoreSpec
from backend.runtime.store.queries import AuditQuery, MoveQuery, RunQuery
from backend.runtime.worker import Ready

# A coordinated move starts this long after it is accepted, at the same tick on every axis:
# time enough for the command to reach each loop process, on a busy machine too.
COORDINATED_LEAD_S = 0.02
__all__ = ["AxisSpec", "ConsoleService", "InvalidInput", "NoAnswer", "Refused"]


def _um_text(value_um: float) -> str:
    """A target in um for a message: to 0.1 nm, or in e-notation when absurdly far (1e308 um
    written out is 300 digits)."""
    return f"{value_um:.4f}" if abs(value_um) < 1e9 else f"{value_um:.6g}"


class JogEnded(Refused):
    """A hold-to-jog renewed after a Stop or E-STOP ended it."""


class InvalidInput(ValueError):  # noqa: N818 - an HTTP 422, named as users see it
    """A value out of its limits: names the field and the limit."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(message)


class ConsoleService:
    def __init__(
        self,
        axes: list[AxisSpec],
        data_dir: Path,
        rt_priority: int | None = 50,
        retention: Retention | None = None,
        store: StoreSpec | None = None,
    ) -> None:
        self.data_dir = data_dir
        self.audit = AuditLog(data_dir / audit.FILENAME)
        self.axes: dict[str, Axis] = {}
        first = axes[0]
        self.recorder = Recorder(data_dir, retention, store)
        for spec in axes:
            self.axes[spec.name] = Axis(
                spec.name,
                spec.stage,
                spec.config,
                spec.sensor_range_m,
                rt_priority,
                self.recorder.move_finished,
                self._write_replay,
                spec.model,
                spec.model_source,
            )
        self.first = self.axes[first.name]
        self.lease = ControlLease(self.audit)
        self.groups: MoveRegistry[MoveGroup] = MoveRegistry()
        self._group_ids = itertools.count(1)
        self.started_wall = time.time()
        self.ready: dict[str, Ready] = {}
        self.commissioning: dict[str, CommissionJob] = {}  # the last job of each axis
        self._commission_lock = threading.Lock()

    def start(self) -> None:
        started: list[Axis] = []
        try:
            for axis in self.axes.values():
                try:
                    self.ready[axis.name] = axis.start()
                except LoopStartError as exc:
                    url = axis.stage_spec.url
                    stage = "the simulated stage" if url == "sim" else f"--stage {url}"
                    raise LoopStartError(f"axis {axis.name}, {stage}: {exc}") from None
                started.append(axis)
                self.recorder.add_axis(axis.name, axis.ring)
        except BaseException:
            for axis in started:
                axis.close()
            raise
        self.recorder.start()
        self.audit.record("server", "start", "ok", axes=list(self.axes))

    def close(self) -> None:
        """Drives to zero, the loops stopped, the recorder and the audit log closed."""
        for job in self.commissioning.values():
            if job.running:
                job.cancel()
                job.join(5.0)
        for axis in self.axes.values():
            axis.close()
        self.recorder.close()
        self.audit.record("server", "stop", "ok")
        self.audit.close()

    def axis(self, name: str | None = None) -> Axis:
        if name is None:
            return self.first
        axis = self.axes.get(name)
        if axis is None:
            raise KeyError(name)
        return axis

    def _write_replay(self, axis: str, replay: dict[str, Any]) -> None:
        folder = self.data_dir / "replays"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{time.strftime('%Y%m%d-%H%M%S')}-{axis}-simulator-stall.json"
        path.write_text(json.dumps(replay, indent=1), encoding="utf-8")
        self.audit.record("server", "simulator stall", "replay written", axis=axis, path=str(path))

    # --- lease -------------------------------------------------------------------------------
    def acquire(self, caller: Caller, takeover: bool = False) -> dict[str, Any]:
        return self.lease.acquire(caller, takeover)

    def release(self, caller: Caller) -> dict[str, Any]:
        return self.lease.release(caller)

    def lease_info(self, caller: Caller | None = None) -> dict[str, Any]:
        return self.lease.info(caller)

    # --- commands ----------------------------------------------------------------------------
    @staticmethod
    def _check_limits(axis: Axis, field: str, target_m: float) -> None:
        cfg = axis.config
        if not cfg.within(target_m):
            raise InvalidInput(
                field,
                f"{field}: the target {_um_text(target_m * 1e6)} um is outside the soft limits "
                f"{um(cfg.soft_min_m):g} to {um(cfg.soft_max_m):g} um",
            )

    def _check_state(self, axis: Axis, caller: Caller, command: str) -> None:
        job = self.commissioning.get(axis.name)
        if job is not None and job.running and command != "commission":
            self.audit.record(caller.name, command, "refused: commissioning", axis=axis.name)
            raise Refused(
                f"axis {axis.name} is being commissioned ({job.step}): wait for it, or cancel "
                f"it (POST /api/v1/axes/{axis.name}/commission/cancel, or Stop)"
            )
        state = axis.state()
        if state.mode.latched:
            reason = state.fault or state.mode
            self.audit.record(caller.name, command, f"refused: {state.mode}", axis=axis.name)
            raise Refused(
                f"axis {axis.name} is in {state.mode} ({reason}); POST /api/v1/reset first"
            )

    def move(
        self,
        caller: Caller,
        target_um: float | None,
        by_um: float | None,
        field: str = "target_um",
        axis_name: str | None = None,
    ) -> MoveRecord:
        axis = self.axis(axis_name)
        if target_um is not None:
            target_m = target_um * 1e-6
        else:
            assert by_um is not None
            state = axis.state()
            base_m = state.target_m if math.isfinite(state.target_m) else state.position_m
            if not math.isfinite(base_m):
                raise Refused("no position reading to move relative to")
            target_m = um(base_m) * 1e-6 + by_um * 1e-6
            field = "by_um" if field == "target_um" else field
        self._check_limits(axis, field, target_m)
        self._check_state(axis, caller, "move")
        self.lease.check(caller, "move")
        record = axis.move(target_m, caller.name)
        self.audit.record(
            caller.name,
            "move",
            "accepted",
            axis=axis.name,
            move_id=record.move_id,
            target_um=um(target_m),
        )
        return record

    def move_all(self, caller: Caller, targets_um: dict[str, float]) -> MoveGroup:
        """A coordinated move: every axis named to its target, all starting at the same tick.
        Every target and every axis's state is checked before any axis moves."""
        if not targets_um:
            raise InvalidInput("targets_um", "targets_um: name at least one axis")
        for name in targets_um:
            if name not in self.axes:
                raise InvalidInput(
                    f"targets_um.{name}",
                    f"targets_um.{name}: no axis {name!r} (axes: {', '.join(self.axes)})",
                )
        for name, target in targets_um.items():
            self._check_limits(self.axes[name], f"targets_um.{name}", target * 1e-6)
        for name in targets_um:
            self._check_state(self.axes[name], caller, "move")
        self.lease.check(caller, "move")
        start = time.monotonic() + COORDINATED_LEAD_S
        group = MoveGroup(
            move_id=f"m{next(self._group_ids):04d}-{time.time_ns() & 0xFFFFFF:06x}",
            client=caller.name,
            start_mono=start,
            received_wall=time.time(),
            moves={
                name: self.axes[name].move(target * 1e-6, caller.name, start)
                for name, target in targets_um.items()
            },
        )
        self.groups.add(group)
        self.audit.record(
            caller.name,
            "move",
            "accepted",
            move_id=group.move_id,
            targets_um={n: m.target_m * 1e6 for n, m in group.moves.items()},
            axis_moves={n: m.move_id for n, m in group.moves.items()},
        )
        return group

    def jog_velocity(
        self,
        caller: Caller,
        velocity_um_s: float,
        axis_name: str | None = None,
        since_halts: int | None = None,
    ) -> None:
        """Jog at velocity_um_s. since_halts (a hold's renewals): the axis's halt count when the
        hold began; a Stop or E-STOP from anyone since then ends the hold for good."""
        problem = JOG_SPEED_UM_S.problem("velocity_um_s", velocity_um_s)
        if problem is not None:
            raise InvalidInput("velocity_um_s", problem)
        axis = self.axis(axis_name)
        if since_halts is not None and axis.halts != since_halts:
            raise JogEnded("a stop ended this jog: release and press again to jog")
        self._check_state(axis, caller, "jog")
        self.lease.check(caller, "jog")
        axis.jog(velocity_um_s * 1e-6)

    def halts(self, axis_name: str | None = None) -> int:
        return self.axis(axis_name).halts

    def jog_stop(self, caller: Caller, axis_name: str | None = None) -> None:
        self.axis(axis_name).jog_stop()
        self.audit.record(caller.name, "jog stop", "accepted")

    def stop(self, caller: Caller, axis_name: str | None = None) -> None:
        """Halt and hold. A safety command: any client, lease or not; every axis unless one
        is named."""
        axes = self.axes.values() if axis_name is None else [self.axis(axis_name)]
        for axis in axes:
            axis.stop()
        self.audit.record(caller.name, "stop", "accepted", axis=axis_name or "all")

    def estop(self, caller: Caller) -> None:
        """Both drives of every axis to zero, latched. Any client, lease or not."""
        for axis in self.axes.values():
            axis.estop()
        self.audit.record(caller.name, "estop", "accepted")

    def reset(self, caller: Caller, axis_name: str | None = None) -> dict[str, Any]:
        """Clear a fault or an e-stop: 409 with the reason when the stage still reports it."""
        self.lease.check(caller, "reset")
        axes = self.axes.values() if axis_name is None else [self.axis(axis_name)]
        results = {}
        for axis in axes:
            answer = axis.reset()
            results[axis.name] = answer
            if not answer.ok:
                self.audit.record(caller.name, "reset", f"refused: {answer.reason}", axis=axis.name)
                raise Refused(f"axis {axis.name}: {answer.reason}")
        self.audit.record(caller.name, "reset", "ok", axis=axis_name or "all")
        return {"status": str(results[self.first.name].mode if axis_name is None else answer.mode)}

    def commission(self, caller: Caller, axis_name: str | None = None) -> dict[str, Any]:
        """Start commissioning an axis at rest (a job; see `commission_view`)."""
        axis = self.axis(axis_name)
        self._check_state(axis, caller, "commission")
        self.lease.check(caller, "commission")
        with self._commission_lock:  # two requests at once: one job
            job = self.commissioning.get(axis.name)
            why = None
            if job is not None and job.running:
                why = f"axis {axis.name} is being commissioned already ({job.step})"
            elif (mode := axis.state().mode) not in (Mode.IDLE, Mode.HOLDING):
                why = f"axis {axis.name} is {mode}: commissioning starts only at rest"
            if why is not None:
                self.audit.record(caller.name, "commission", f"refused: {why}", axis=axis.name)
                raise Refused(why)
            url = axis.stage_spec.url
            stage = "the console's simulated stage" if url == "sim" else f"the stage at {url}"
            job = CommissionJob(axis, self.data_dir, caller.name, f"axis {axis.name}, {stage}")
            self.commissioning[axis.name] = job
            job.start()
        self.audit.record(caller.name, "commission", "accepted", axis=axis.name)
        return job.view()

    def commission_view(self, axis_name: str | None = None) -> dict[str, Any]:
        axis = self.axis(axis_name)
        job = self.commissioning.get(axis.name)
        if job is None:
            return {"axis": axis.name, "state": "none", "model": axis.model_source}
        return job.view()

    def commission_cancel(self, caller: Caller, axis_name: str | None = None) -> dict[str, Any]:
        """Stop commissioning (any client, as Stop): the experiment under way ends with the
        drives at zero, the table halts and holds, the model before stays."""
        axis = self.axis(axis_name)
        job = self.commissioning.get(axis.name)
        if job is None or not job.running:
            axis.stop()
        else:
            job.cancel()
        self.audit.record(caller.name, "commission cancel", "accepted", axis=axis.name)
        return self.commission_view(axis.name)

    def inject_fault(self, caller: Caller, fault: str, axis_name: str | None = None) -> None:
        self.axis(axis_name).inject(fault)
        self.audit.record(caller.name, "inject fault", "accepted", fault=fault)

    def clear_faults(self, caller: Caller, axis_name: str | None = None) -> None:
        self.axis(axis_name).clear_faults()
        self.audit.record(caller.name, "clear faults", "ok")

    def update_config(
        self, caller: Caller, changes: dict[str, Any], axis_name: str | None = None
    ) -> dict[str, Any]:
        axis = self.axis(axis_name)
        cfg = axis.config
        lo = changes.get("soft_min_um", um(cfg.soft_min_m)) * 1e-6
        hi = changes.get("soft_max_um", um(cfg.soft_max_m)) * 1e-6
        if lo < axis.sensor_min_m:
            raise InvalidInput(
                "soft_min_um",
                f"soft_min_um must be >= the sensor's {um(axis.sensor_min_m):g} um",
            )
        if hi > axis.sensor_max_m:
            raise InvalidInput(
                "soft_max_um",
                f"soft_max_um must be <= the sensor's {um(axis.sensor_max_m):g} um",
            )
        if hi <= lo:
            raise InvalidInput("soft_max_um", "soft_max_um must be greater than soft_min_um")
        if "controller" in changes and changes["controller"] not in CONTROLLER_NAMES:
            raise InvalidInput(
                "controller", f"controller must be one of {', '.join(CONTROLLER_NAMES)}"
            )
        self.lease.check(caller, "config")
        axis_changes = set(changes) - {"retention_max_mb", "retention_max_days"}
        job = self.commissioning.get(axis.name)
        if axis_changes and job is not None and job.running:
            self._check_state(axis, caller, "config")  # refused: it measures under this config
        new = replace(cfg, soft_min_m=lo, soft_max_m=hi)
        if "tolerance_nm" in changes:
            new = replace(new, tolerance_m=changes["tolerance_nm"] * 1e-9)
        if "move_timeout_s" in changes:
            new = replace(new, move_timeout_s=changes["move_timeout_s"])
        if "following_error_um" in changes:
            new = replace(new, following_error_m=changes["following_error_um"] * 1e-6)
        if "controller" in changes:
            new = replace(new, controller=changes["controller"])
        answer = axis.configure(new)
        if not answer.ok:
            self.audit.record(caller.name, "config", f"refused: {answer.reason}", changes=changes)
            raise Refused(str(answer.reason))
        self.recorder.set_tolerance(axis.name, new.tolerance_m)
        self._retain(changes)
        self.audit.record(caller.name, "config", "ok", axis=axis.name, changes=changes)
        return self.config(axis.name)

    def _retain(self, changes: dict[str, Any]) -> None:
        """The retention limits in changes (0: no limit), applied at the recorder's next pass."""
        keep = self.recorder.retention
        if "retention_max_mb" in changes:
            mb = changes["retention_max_mb"]
            keep = replace(keep, max_bytes=round(mb * 1e6) if mb > 0 else None)
        if "retention_max_days" in changes:
            days = changes["retention_max_days"]
            keep = replace(keep, max_age_s=days * 86_400.0 if days > 0 else None)
        self.recorder.set_retention(keep)

    def telemetry_mb(self) -> float:
        return round(self.recorder.telemetry_bytes() / 1e6, 3)

    def config(self, axis_name: str | None = None) -> dict[str, Any]:
        axis = self.axis(axis_name)
        c = axis.config
        keep = self.recorder.retention
        return {
            "retention_max_mb": None if keep.max_bytes is None else keep.max_bytes / 1e6,
            "retention_max_days": None if keep.max_age_s is None else keep.max_age_s / 86_400.0,
            "soft_min_um": um(c.soft_min_m),
            "soft_max_um": um(c.soft_max_m),
            "tolerance_nm": round(c.tolerance_m * 1e9, 6),
            "move_timeout_s": c.move_timeout_s,
            "following_error_um": um(c.following_error_m),
            "controller": c.controller,
            "sensor_min_um": um(axis.sensor_min_m),
            "sensor_max_um": um(axis.sensor_max_m),
            "limits": {
                key: {"min": limit.low, "max": limit.high, "unit": limit.unit}
                for key, limit in SETTING_LIMITS.items()
            },
            "jog_speed_um_s": {
                "min": JOG_SPEED_UM_S.low,
                "max": JOG_SPEED_UM_S.high,
                "unit": JOG_SPEED_UM_S.unit,
            },
        }

    def state(self, axis_name: str | None = None) -> dict[str, Any]:
        """The latest state of an axis, every number finite or null."""
        s = self.axis(axis_name).state()
        error_m = s.target_m - s.position_m
        out = {
            "mode": str(s.mode),
            "position_um": um(s.position_m),
            "target_um": um(s.target_m),
            "error_nm": round(error_m * 1e9, 3) + 0.0,  # never -0
            "in_position": s.in_position,
            "vcm_voltage_v": s.vcm_voltage_v,
            "pzt_voltage_v": s.pzt_voltage_v,
            "coil_current_a": s.current_a,
            "fault": s.fault,
            "time_s": s.time_s,
            "pulses": s.pulses,
            "seq": s.seq,
            "lag_ms": s.lag_s * 1e3,
            "overruns": s.overruns,
        }
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in out.items()
        }

    def diagnostics(self, axis_name: str | None = None) -> dict[str, Any]:
        axis = self.axis(axis_name)
        s = axis.state()
        lags = axis.shared.lags()
        median = p99 = p999 = worst = 0.0
        if lags.size:
            qs = np.percentile(lags, [50, 99, 99.9, 100]) * 1e3
            median, p99, p999, worst = (float(v) for v in qs)
        ready = axis.ready
        return {
            "axis": axis.name,
            "ticks": s.ticks,
            "exchanges": s.iterations,
            "overruns": s.overruns,
            "lag_median_ms": median,
            "lag_p99_ms": p99,
            "lag_p999_ms": p999,
            "lag_max_ms": worst,
            "lag_window_ticks": int(lags.size),
            "late_exchanges": s.late_exchanges,
            "max_readings_per_exchange": s.max_batch,
            "pulses_dropped": s.pulses_dropped,
            "horizon_ticks": s.horizon_ticks,
            "recorder_lost_samples": self.recorder.lost_samples,
            "store": self.recorder.store.where,
            "store_errors": self.recorder.store_errors,
            "store_last_error": self.recorder.last_store_error,
            "loop_alive": axis.loop.alive,
            "loop_pid": axis.loop.pid,
            "loop_restarts": axis.loop.restarts,
            "loop_lost": axis.loop.lost,
            "realtime": ready.realtime if ready is not None else None,
            "realtime_text": ready.realtime_text if ready is not None else None,
            "stage": ready.stage_url if ready is not None else None,
            "board_realtime": ready.board_realtime if ready is not None else None,
            "link": axis.link,
        }

    def runs(self, query: RunQuery | None = None) -> list[dict[str, Any]]:
        return self.recorder.runs(query)

    def past_moves(self, query: MoveQuery | None = None) -> list[dict[str, Any]]:
        return self.recorder.moves(query)

    def audit_entries(self, query: AuditQuery | None = None) -> list[dict[str, Any]]:
        return self.recorder.audit(query)

    def move_record(self, move_id: str, axis_name: str | None = None) -> MoveRecord | None:
        if axis_name is not None:
            return self.axis(axis_name).moves.get(move_id)
        for axis in self.axes.values():
            record = axis.moves.get(move_id)
            if record is not None:
                return record
        return None
