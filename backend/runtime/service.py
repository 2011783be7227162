"""The console as a service: one object that owns the stage, the loop, the recorder, the audit
log and the control lease. The API validates requests and calls it; it only checks state and
queues commands, so no request waits for the control loop.
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from backend.control.tunings import CONTROLLER_NAMES
from backend.hardware.stage import Stage
from backend.runtime import commands as cmd
from backend.runtime.audit import AuditLog
from backend.runtime.loop import ControlLoop, LoopConfig, MoveRecord
from backend.runtime.recorder import Recorder, list_runs
from backend.runtime.telemetry import TelemetryRing

SOFT_MARGIN_M = 5e-6
MAX_JOG_SPEED_M_S = 5e-3
LEASE_IDLE_S = 300.0


class InvalidInput(ValueError):  # noqa: N818 - an HTTP 422, named as users see it
    """A value out of its limits: names the field and the limit."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(message)


class Refused(RuntimeError):  # noqa: N818 - an HTTP 409
    """A command refused by state (fault, e-stop, another client holds control)."""


@dataclass(slots=True)
class Lease:
    holder: str | None = None
    since_wall: float = 0.0
    last_used_wall: float = 0.0


class ConsoleService:
    def __init__(self, stage: Stage, data_dir: Path, sensor_range_m: tuple[float, float]) -> None:
        self.stage = stage
        self.data_dir = data_dir
        self.sensor_min_m, self.sensor_max_m = sensor_range_m
        self.ring = TelemetryRing()
        self.audit = AuditLog(data_dir / "audit.jsonl")
        self.recorder = Recorder(self.ring, data_dir)
        config = LoopConfig(self.sensor_min_m + SOFT_MARGIN_M, self.sensor_max_m - SOFT_MARGIN_M)
        self.loop = ControlLoop(stage, config, self.ring, self.recorder.move_finished)
        self.lease = Lease()
        self._lock = threading.Lock()
        self.started_wall = time.time()

    def start(self) -> None:
        self.recorder.start()
        self.loop.start()
        self.audit.record("server", "start", "ok", stage=self.stage.name)

    def close(self) -> None:
        """Drives to zero, the loop stopped, the recorder and the audit log closed."""
        self.loop.stop()
        self.recorder.close()
        self.audit.record("server", "stop", "ok")
        self.audit.close()
        self.stage.close()

    # --- lease -------------------------------------------------------------------------------
    def _check_lease(self, client: str) -> None:
        now = time.time()
        with self._lock:
            lease = self.lease
            if lease.holder is not None and now - lease.last_used_wall > LEASE_IDLE_S:
                self.audit.record(lease.holder, "lease expired", "released")
                lease.holder = None
            if lease.holder is None:
                lease.holder, lease.since_wall = client, now
                self.audit.record(client, "lease acquire", "ok", implicit=True)
            elif lease.holder != client:
                raise Refused(
                    f"control is held by {lease.holder!r}; take it over with "
                    "POST /api/v1/lease/takeover"
                )
            lease.last_used_wall = now

    def acquire(self, client: str, takeover: bool = False) -> dict[str, Any]:
        now = time.time()
        with self._lock:
            lease = self.lease
            if lease.holder not in (None, client) and not takeover:
                self.audit.record(client, "lease acquire", f"refused: held by {lease.holder}")
                raise Refused(f"control is held by {lease.holder!r}")
            previous = lease.holder
            lease.holder, lease.since_wall, lease.last_used_wall = client, now, now
        self.audit.record(
            client, "lease takeover" if takeover else "lease acquire", "ok", previous=previous
        )
        return self.lease_info()

    def release(self, client: str) -> dict[str, Any]:
        with self._lock:
            if self.lease.holder not in (None, client):
                raise Refused(f"control is held by {self.lease.holder!r}, not by {client!r}")
            self.lease.holder = None
        self.audit.record(client, "lease release", "ok")
        return self.lease_info()

    def lease_info(self) -> dict[str, Any]:
        lease = self.lease
        return {
            "holder": lease.holder,
            "since_s": (time.time() - lease.since_wall) if lease.holder else None,
        }

    # --- commands ----------------------------------------------------------------------------
    def _check_limits(self, field: str, target_m: float) -> None:
        cfg = self.loop.config
        if not (math.isfinite(target_m) and cfg.soft_min_m <= target_m <= cfg.soft_max_m):
            raise InvalidInput(
                field,
                f"{field}: the target {target_m * 1e6:.4f} um is outside "
                f"the soft limits {cfg.soft_min_m * 1e6:g} to "
                f"{cfg.soft_max_m * 1e6:g} um",
            )

    def _check_state(self, client: str, command: str) -> None:
        mode = self.loop.snapshot.mode
        if mode in ("fault", "estop"):
            reason = self.loop.snapshot.fault or mode
            self.audit.record(client, command, f"refused: {mode}")
            raise Refused(f"the stage is in {mode} ({reason}); POST /api/v1/reset first")

    def move(
        self, client: str, target_um: float | None, by_um: float | None, field: str = "target_um"
    ) -> MoveRecord:
        received = time.perf_counter()
        snap = self.loop.snapshot
        if target_um is not None:
            target_m = target_um * 1e-6
        else:
            assert by_um is not None
            base = snap.target_um if math.isfinite(snap.target_um) else snap.position_um
            if not math.isfinite(base):
                raise Refused("no position reading to move relative to")
            target_m = (base + by_um) * 1e-6
            field = "by_um" if field == "target_um" else field
        self._check_limits(field, target_m)
        self._check_state(client, "move")
        self._check_lease(client)
        record = MoveRecord(uuid.uuid4().hex[:12], target_m, client, received)
        self.loop.register_move(record)
        self.loop.submit(cmd.Move(record.move_id, target_m, client))
        self.audit.record(
            client, "move", "accepted", move_id=record.move_id, target_um=target_m * 1e6
        )
        return record

    def jog_velocity(self, client: str, velocity_um_s: float) -> None:
        if abs(velocity_um_s) > MAX_JOG_SPEED_M_S * 1e6:
            raise InvalidInput(
                "velocity_um_s", f"velocity_um_s must be within +/-{MAX_JOG_SPEED_M_S * 1e6:g} um/s"
            )
        self._check_state(client, "jog")
        self._check_lease(client)
        self.loop.submit(cmd.JogVelocity(velocity_um_s * 1e-6, client))

    def jog_stop(self, client: str) -> None:
        self.loop.submit(cmd.JogStop(client))
        self.audit.record(client, "jog stop", "accepted")

    def stop(self, client: str) -> None:
        # Stop and e-stop are safety commands: any client may send them, lease or not.
        self.loop.submit(cmd.Stop(client))
        self.audit.record(client, "stop", "accepted")

    def estop(self, client: str) -> None:
        self.loop.submit(cmd.Estop(client))
        self.audit.record(client, "estop", "accepted")

    def reset(self, client: str) -> None:
        self._check_lease(client)
        self.loop.submit(cmd.Reset(client))
        self.audit.record(client, "reset", "accepted")

    def inject_fault(self, client: str, fault: str) -> None:
        self.loop.submit(cmd.InjectFault(fault, client))
        self.audit.record(client, "inject fault", "accepted", fault=fault)

    def update_config(self, client: str, changes: dict[str, Any]) -> dict[str, Any]:
        cfg = self.loop.config
        lo = changes.get("soft_min_um", cfg.soft_min_m * 1e6) * 1e-6
        hi = changes.get("soft_max_um", cfg.soft_max_m * 1e6) * 1e-6
        if lo < self.sensor_min_m:
            raise InvalidInput(
                "soft_min_um", f"soft_min_um must be >= the sensor's {self.sensor_min_m * 1e6:g} um"
            )
        if hi > self.sensor_max_m:
            raise InvalidInput(
                "soft_max_um", f"soft_max_um must be <= the sensor's {self.sensor_max_m * 1e6:g} um"
            )
        if hi <= lo:
            raise InvalidInput("soft_max_um", "soft_max_um must be greater than soft_min_um")
        if "controller" in changes and changes["controller"] not in CONTROLLER_NAMES[:2]:
            raise InvalidInput("controller", "controller must be hybrid or paper")
        self._check_lease(client)
        new: dict[str, Any] = {"soft_min_m": lo, "soft_max_m": hi}
        if "tolerance_nm" in changes:
            new["tolerance_m"] = changes["tolerance_nm"] * 1e-9
        if "move_timeout_s" in changes:
            new["move_timeout_s"] = changes["move_timeout_s"]
        if "following_error_um" in changes:
            new["following_error_m"] = changes["following_error_um"] * 1e-6
        if "controller" in changes and changes["controller"] != cfg.controller:
            if self.loop.snapshot.mode not in ("idle", "holding", "fault", "estop"):
                raise Refused("the controller can change only while the stage is at rest")
            new["controller"] = changes["controller"]
        self.loop.update_config(**new)
        if "controller" in new:
            self.loop.submit(cmd.SetController(new["controller"], client))
        self.audit.record(client, "config", "ok", changes=changes)
        return self.config()

    def config(self) -> dict[str, Any]:
        c = self.loop.config
        return {
            "soft_min_um": c.soft_min_m * 1e6,
            "soft_max_um": c.soft_max_m * 1e6,
            "tolerance_nm": c.tolerance_m * 1e9,
            "move_timeout_s": c.move_timeout_s,
            "following_error_um": c.following_error_m * 1e6,
            "controller": c.controller,
            "sensor_min_um": self.sensor_min_m * 1e6,
            "sensor_max_um": self.sensor_max_m * 1e6,
        }

    def state(self) -> dict[str, Any]:
        s = asdict(self.loop.snapshot)
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in s.items()
        }

    def runs(self) -> list[dict[str, Any]]:
        return list_runs(self.data_dir)
