"""One axis as an EPICS motor record (`{prefix}{axis}`), with its extra PVs beside it.

The record follows the motor record's contract as ophyd's `EpicsMotor` and ophyd-async's `Motor`
rely on it:

- a put to .VAL (or .TWF/.TWR) starts a move on the console; .DMOV goes 1 -> 0 -> 1 exactly
  once per move, and the put completes only when the move has ended: settled within the
  tolerance (.RDBD), or not (stopped, failed, e-stopped, the console lost), in which case the
  put fails and .RBV carries an alarm (MINOR for a stop, MAJOR for a fault);
- a put to .VAL that cannot move (outside the limits, a read-only IOC, the console lost or
  refusing it) fails, and DMOV still goes 1 -> 0 -> 1 with .RBV in a MAJOR alarm: a client
  that waits for DMOV (EpicsMotor) gets its answer;
- a new .VAL mid-move supersedes the old target without a DMOV toggle; every put pending
  completes with the move that ends the motion;
- .RBV is the sensor's reading, at up to RBV_RATE_HZ while moving and on every change at rest,
  and is brought up to date before .DMOV goes to 1 (no stale position at the end of a move);
- .HLM/.LLM (user) and .DHLM/.DLLM (dial) are the console's soft limits, written through to it,
  and the control limits of .VAL; .RDBD is the console's in-position tolerance;
- user = dial + .OFF (.DIR Pos only); .SET Set with .FOFF Variable redefines the user position by
  changing .OFF; with .FOFF Frozen it is refused (the console's sensor is absolute).

Units are the console's: micrometres (EGU um, PREC 3 shows the nanometre).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import TYPE_CHECKING, Any

from caproto import AlarmSeverity, AlarmStatus, ChannelAlarm, ChannelType, SkipWrite
from caproto.server import PVGroup, pvproperty

from backend.client import ConsoleError
from backend.records import Mode, MoveStatus

if TYPE_CHECKING:
    from backend.ioc.server import ConsoleLink

log = logging.getLogger("piezo-console.ioc")

RBV_RATE_HZ = 200.0  # .RBV updates while moving (and at most this often at rest)
POLL_MOVE_S = 0.002  # how often a pending move's record is read from the console
# After the last .RBV of a move is posted, the put completes this much later: caproto sends
# monitor updates from their own task (batched for up to 2 ms, see backend.ioc), the put's
# answer at once; a client reading .RBV when its put completes must see the final position.
FLUSH_S = 0.003
MRES_UM = 0.00001
PREC = 3
MAX_SPEED_UM_S = 8000.0  # the rough move's cruise speed on the reference stage
ACCEL_TIME_S = 0.02
EPICS_STRING_MAX = 255

# .MSTA bits, as the motor record defines them
MSTA_DIRECTION = 1 << 0
MSTA_DONE = 1 << 1
MSTA_PLUS_LS = 1 << 2
MSTA_POSITION = 1 << 5  # closed-loop position control
MSTA_PRESENT = 1 << 8  # encoder present
MSTA_PROBLEM = 1 << 9
MSTA_MOVING = 1 << 10
MSTA_COMM_ERR = 1 << 12
MSTA_MINUS_LS = 1 << 13

# Moving on another client's command (the page, a script): DMOV 0 while in these. Not
# "stopping": a stop ends a motion, and one of ours has ended (its put done) before the table
# has braked; counting the brake as a motion would toggle DMOV a second time.
# Modes as the console spells them (records.Mode): driven towards a target of its own, or
# any motion at all (a stop under way included), or latched (drives at zero until a reset).
_MOVING_MODES = frozenset(m for m in Mode if m.moving and m is not Mode.STOPPING)
_IN_MOTION = frozenset(m for m in Mode if m.moving)
_LATCHED_MODES = frozenset(m for m in Mode if m.latched)


class MoveRefused(Exception):  # noqa: N818 - what a CA client is told, as it reads
    """A put the IOC or the console refused: nothing moved."""


class MoveEnded(Exception):  # noqa: N818
    """A move that ended without settling (stopped, failed, e-stopped, console lost)."""


def _text(value: str) -> str:
    return value if len(value) <= EPICS_STRING_MAX else value[: EPICS_STRING_MAX - 3] + "..."


class AxisRecord(PVGroup):
    """The motor record of one axis and its extra PVs (:MODE, :ERROR_NM, :FAULT, :PULSES)."""

    motor = pvproperty(
        value=0.0, name="", record="motor", precision=PREC, units="um", doc="the axis (um)"
    )
    mode = pvproperty(
        value="unknown", name=":MODE", dtype=ChannelType.STRING, read_only=True,
        doc="the axis's mode on the console",
    )  # fmt: skip
    error_nm = pvproperty(
        value=0.0, name=":ERROR_NM", read_only=True, precision=1, units="nm",
        doc="target minus position (nm); 0 with no target",
    )  # fmt: skip
    fault = pvproperty(
        value="", name=":FAULT", dtype=ChannelType.CHAR, max_length=EPICS_STRING_MAX,
        report_as_string=True, read_only=True, doc="the fault's cause ('' when none)",
    )  # fmt: skip
    pulses = pvproperty(value=0, name=":PULSES", read_only=True, doc="PZT pulses fired since start")

    link: ConsoleLink
    axis: str

    def setup(self, link: ConsoleLink, axis: str) -> None:
        self.link, self.axis = link, axis
        self.client = link.client.axis(axis)
        self.generation = 0  # moves started; a new one supersedes the one under way
        self.pending = False  # a move of ours under way (its puts wait for its end)
        self.move_id: str | None = None
        self.config_at = 0.0  # when a limit of ours was last written (monotonic)
        self.done = asyncio.Event()
        self.done.set()
        self.ended_at = -math.inf  # monotonic: when a move of ours last ended
        self.outcome: str | None = None  # None: settled; else why the move did not
        self.outcome_severity = AlarmSeverity.NO_ALARM
        self.external = False  # moving on another client's command
        self.position_um = math.nan
        self.last_sample = (-math.inf, math.nan)  # (stage time, value) of the last sample posted
        self.posted_um = math.nan  # the reading .RBV shows (dial)
        self.settled_hold = False  # a move has ended: ignore samples still from its motion
        self.console_mode = "unknown"
        # The console's target, and the one it held at when last at rest: a re-trim in
        # precision at the target it holds (the table crept 20 nm after a stop) is holding, not
        # a motion; DMOV toggled twice for one stopped move.
        self.console_target: float | None = None
        self.rest_target: float | None = None
        self.lost = True
        self.follower: asyncio.Task[None] | None = None

    # --- helpers -------------------------------------------------------------------------
    @property
    def f(self) -> Any:
        return self.motor.field_inst

    @property
    def offset(self) -> float:
        return float(self.f.user_offset.value)

    def user(self, dial: float) -> float:
        return dial + self.offset

    def dial(self, user: float) -> float:
        return user - self.offset

    def refuse_if_read_only(self) -> None:
        if self.link.read_only:
            raise MoveRefused(f"{self.link.prefix}{self.axis}: this IOC is read-only (--read-only)")

    def refuse_if_lost(self) -> None:
        if self.link.lost:
            raise MoveRefused(f"the console at {self.link.url} does not answer: nothing moved")

    async def init_fields(self, info: dict[str, Any]) -> None:
        f = self.f
        # caproto gives every field of a record one alarm, and any client put to any field
        # (STOP, TWV, ...) resets it; the readbacks carry the move's alarm, so they get one
        # of their own.
        own = ChannelAlarm()
        for pv in (f.user_readback_value, f.dial_readback_value):
            pv.alarm = own  # caproto's setter moves the PV from the old alarm to this one
        for pv in self.f.pvdb.values():
            if hasattr(pv, "precision"):
                await pv.write_metadata(precision=PREC)
        await f.engineering_units.write("um", verify_value=False)
        await f.motor_step_size.write(MRES_UM, verify_value=False)
        await f.encoder_step_size.write(MRES_UM, verify_value=False)
        await f.steps_per_revolution.write(1000, verify_value=False)
        await f.egu_s_per_revolution.write(MRES_UM * 1000, verify_value=False)
        await f.velocity.write(MAX_SPEED_UM_S, verify_value=False)
        await f.max_velocity.write(MAX_SPEED_UM_S, verify_value=False)
        await f.base_velocity.write(0.0, verify_value=False)
        await f.seconds_to_velocity.write(ACCEL_TIME_S, verify_value=False)
        await f.tweak_step_size.write(1.0, verify_value=False)
        await f.output_specification.write(f"console axis {self.axis}"[:39], verify_value=False)
        await f.description.write(f"piezo-VCM stage {self.axis}", verify_value=False)
        await f.stop_pause_move_go.write("Go", verify_value=False)
        await f.done_moving_to_value.write(1, verify_value=False)
        await f.motor_is_moving.write(0, verify_value=False)
        await self.apply_config(info["config"])
        state = info["state"]
        if state.get("position_um") is not None:
            self.position_um = float(state["position_um"])
            await self.motor.write(self.user(self.position_um), verify_value=False)
            await self.post_position(force=True)
        await self.apply_state(state)

    async def apply_config(self, config: dict[str, Any], asked_at: float | None = None) -> None:
        """The console's soft limits and tolerance, in the record's fields. `asked_at`
        (monotonic): when the poll was sent; one sent before a limit of ours was written would
        put the old limit back (seen once: .DHLM read 485 right after .HLM 400)."""
        if asked_at is not None and asked_at < self.config_at:
            return
        f = self.f
        lo, hi = float(config["soft_min_um"]), float(config["soft_max_um"])
        rdbd = float(config["tolerance_nm"]) / 1000.0
        if f.dial_low_limit.value != lo:
            await f.dial_low_limit.write(lo, verify_value=False)
        if f.dial_high_limit.value != hi:
            await f.dial_high_limit.write(hi, verify_value=False)
        ulo, uhi = self.user(lo), self.user(hi)
        if f.user_low_limit.value != ulo:
            await f.user_low_limit.write(ulo, verify_value=False)
        if f.user_high_limit.value != uhi:
            await f.user_high_limit.write(uhi, verify_value=False)
        if f.retry_deadband.value != rdbd:
            await f.retry_deadband.write(rdbd, verify_value=False)
        m = self.motor
        if f.set_use_switch.value == "Set":
            return  # VAL's control limits stay lifted until Use (see the SET putter)
        if m.lower_ctrl_limit != ulo or m.upper_ctrl_limit != uhi:
            await m.write_metadata(lower_ctrl_limit=ulo, upper_ctrl_limit=uhi)
            await f.dial_desired_value.write_metadata(lower_ctrl_limit=lo, upper_ctrl_limit=hi)

    async def apply_state(self, state: dict[str, Any], asked_at: float | None = None) -> None:
        """The console's view of the axis, polled: mode, error, fault, pulses, limit flags.
        `asked_at` (monotonic): when the poll was sent. A poll sent before a move of ours ended
        saw that move: its "rough" is no motion of another client's (on a busy host one came
        back after the stop had ended the move, and DMOV toggled twice)."""
        if asked_at is not None and asked_at < self.ended_at:
            return
        mode = str(state.get("mode", "unknown"))
        if mode != self.mode.value:
            await self.mode.write(mode, verify_value=False)
        fault = state.get("fault") or ""
        if fault != self.fault.value:
            await self.fault.write(_text(fault), verify_value=False)
        error = state.get("error_nm")
        error = 0.0 if error is None else round(float(error), 1)
        if error != self.error_nm.value:
            await self.error_nm.write(error, verify_value=False)
        pulses = int(state.get("pulses", 0))
        if pulses != self.pulses.value:
            await self.pulses.write(pulses, verify_value=False)
        if asked_at is not None and asked_at < self.ended_at:
            return  # a move of ours ended while the fields above were written: asked before
        self.console_mode = mode
        target = state.get("target_um")
        self.console_target = None if target is None else float(target)
        if mode not in _MOVING_MODES:
            # Stopping, the target is the halt point, where the table will hold: a re-trim
            # there next is no motion, though no poll saw it holding in between (on a busy
            # host one saw stopping, then precision, and DMOV toggled a second time).
            self.rest_target = self.console_target
        await self.update_status()

    async def update_status(self) -> None:
        """.HLS/.LLS, .MSTA and the alarm of .RBV at rest, from what is known now."""
        f = self.f
        pos = self.position_um
        rdbd = float(f.retry_deadband.value)
        hls = int(math.isfinite(pos) and pos >= float(f.dial_high_limit.value) - rdbd)
        lls = int(math.isfinite(pos) and pos <= float(f.dial_low_limit.value) + rdbd)
        if f.user_high_limit_switch.value != hls:
            await f.user_high_limit_switch.write(hls, verify_value=False)
        if f.user_low_limit_switch.value != lls:
            await f.user_low_limit_switch.write(lls, verify_value=False)
        moving = self.pending or self.external
        problem = self.console_mode in _LATCHED_MODES or self.link.lost
        msta = MSTA_POSITION | MSTA_PRESENT
        msta |= MSTA_DIRECTION if f.direction_of_travel.value else 0
        msta |= MSTA_MOVING if moving else MSTA_DONE
        msta |= MSTA_PLUS_LS if hls else 0
        msta |= MSTA_MINUS_LS if lls else 0
        msta |= MSTA_PROBLEM if problem else 0
        msta |= MSTA_COMM_ERR if self.link.lost else 0
        if f.motor_status.value != msta:
            await f.motor_status.write(msta, verify_value=False)
        if not self.pending:
            # At rest, .RBV's alarm is the console's state: MAJOR in fault or e-stop.
            severity = AlarmSeverity.MAJOR_ALARM if problem else self.outcome_severity
            if self.console_mode in _LATCHED_MODES and not self.link.lost:
                await self.set_alarm(AlarmStatus.STATE, AlarmSeverity.MAJOR_ALARM)
            elif not self.link.lost and severity == AlarmSeverity.NO_ALARM:
                await self.set_alarm(AlarmStatus.NO_ALARM, AlarmSeverity.NO_ALARM)
        # An external move (the page, a script): the record shows it moving, as it would.
        retrim = self.console_mode == "precision" and self.console_target == self.rest_target
        external = self.console_mode in _MOVING_MODES and not retrim and not self.pending
        if external != self.external:
            self.external = external
            await f.motor_is_moving.write(int(external), verify_value=False)
            await f.done_moving_to_value.write(int(not external), verify_value=False)

    async def set_alarm(self, status: AlarmStatus, severity: AlarmSeverity) -> None:
        rbv = self.f.user_readback_value
        if rbv.alarm.severity != severity or rbv.alarm.status != status:
            for pv in (rbv, self.f.dial_readback_value, self.motor, self.mode):
                await pv.alarm.write(status=status, severity=severity)

    async def sample(self, position_um: float | None, t_s: float | None, mode: str = "") -> None:
        """A telemetry sample (1 kHz, stage time t_s): the reading, posted when it changed, at
        most RBV_RATE_HZ in stage time. The WebSocket brings 25 ms of samples a message, so a
        moving stage's .RBV goes out in bursts of five, each a reading 5 ms apart."""
        if position_um is None or t_s is None:
            return
        if self.settled_hold:
            # The WebSocket's samples lag by tens of ms: after a move has ended, those still on
            # their way were taken while the table moved, and would put .RBV back on the
            # approach (0.47 um off, read after the put completed). Until a sample at rest.
            if mode in _IN_MOTION:
                return
            self.settled_hold = False
        self.position_um = position_um
        last_t, last_v = self.last_sample
        if position_um == last_v or 0.0 <= t_s - last_t < 1.0 / RBV_RATE_HZ:
            return
        self.last_sample = (t_s, position_um)
        await self.post_position()

    async def post_position(
        self,
        force: bool = False,
        alarm: tuple[AlarmStatus, AlarmSeverity] | None = None,
    ) -> None:
        """.RBV (and .DRBV, .RRBV, .DIFF) from the latest reading; with `alarm`, the readback
        carries that alarm in the same update (a client sees position and alarm together).
        `force`: post it even if unchanged (the end of a move)."""
        pos = self.position_um
        if not math.isfinite(pos):
            return
        if not force and pos == self.posted_um:
            return
        self.posted_um = pos
        f = self.f
        user = round(self.user(pos), 6)
        # verify_value=False: caproto's value check would reset the alarm (it judges the value
        # against alarm limits, which a readback has none of).
        rbv = f.user_readback_value
        if alarm is None:
            await rbv.write(user, verify_value=False)
        else:
            await rbv.write(user, verify_value=False, status=alarm[0], severity=alarm[1])
        await f.dial_readback_value.write(round(pos, 6), verify_value=False)
        await f.raw_readback_value.write(round(pos / MRES_UM), verify_value=False)
        diff = round(float(f.dial_desired_value.value) - pos, 6)
        await f.difference_dval_drbv.write(diff, verify_value=False)

    # --- motion --------------------------------------------------------------------------
    async def move_to(self, user_target: float) -> None:
        """Move to a user position; returns when the move has settled, raises if it did not."""
        try:
            self.refuse_if_read_only()
            self.refuse_if_lost()
        except MoveRefused as exc:
            await self.refused(str(exc))
            raise
        f = self.f
        dial = self.dial(user_target)
        lo, hi = float(f.dial_low_limit.value), float(f.dial_high_limit.value)
        if not lo <= dial <= hi:
            await f.limit_violation.write(1, verify_value=False)
            why = (
                f"{user_target:.{PREC}f} um is outside the soft limits "
                f"{self.user(lo):.{PREC}f} to {self.user(hi):.{PREC}f} um: nothing moved"
            )
            await self.refused(why)
            raise MoveRefused(why)
        if f.limit_violation.value:
            await f.limit_violation.write(0, verify_value=False)
        self.generation += 1
        generation = self.generation
        starting = not self.pending
        if starting:
            self.pending = True  # ours from now (the poll does not take it for another's)
            self.outcome, self.outcome_severity = None, AlarmSeverity.NO_ALARM
            # The follower of the motion before may still be asleep between its polls: woken
            # with pending set again, it would read the last motion's move and end this one
            # with that one's outcome. It waits for this move's id instead.
            self.move_id = None
            self.done.clear()
        try:  # the move first: the record's fields follow once the console has it
            accepted = await self.client.move(target_um=dial, wait=False)
        except ConsoleError as exc:
            why = f"the console refused the move: {exc}"
            if starting and generation == self.generation:
                self.pending = False
                await self.refused(why)
                self.done.set()
            raise MoveRefused(why) from exc
        if starting:
            self.external = False
            self.settled_hold = False  # this move's samples are the news now
            await self.set_alarm(AlarmStatus.NO_ALARM, AlarmSeverity.NO_ALARM)
            await f.done_moving_to_value.write(0, verify_value=False)
            await f.motor_is_moving.write(1, verify_value=False)
        await f.direction_of_travel.write(int(dial >= self.position_um), verify_value=False)
        await f.dial_desired_value.write(dial, verify_value=False)
        if generation != self.generation:
            return await self.wait_end()  # superseded while it was being sent
        self.move_id = accepted["move_id"]
        if self.follower is None or self.follower.done():
            self.follower = asyncio.create_task(self.follow())
        await self.wait_end()

    async def refused(self, why: str) -> None:
        """A move refused, nothing moved: .DMOV 1 -> 0 -> 1 all the same, with .RBV in a MAJOR
        alarm, as a motor record answers a move it cannot make. EpicsMotor puts .VAL without
        waiting and ends its move on DMOV's return to 1: with DMOV left at 1, its plan waited
        for good. Not while a motion is under way (a refused new target leaves it running)."""
        if self.pending or self.external:
            return
        log.warning("%s%s: %s", self.link.prefix, self.axis, why)
        f = self.f
        self.outcome_severity = AlarmSeverity.MAJOR_ALARM
        await self.set_alarm(AlarmStatus.STATE, AlarmSeverity.MAJOR_ALARM)
        await f.done_moving_to_value.write(0, verify_value=False)
        await f.motor_is_moving.write(1, verify_value=False)
        await f.motor_is_moving.write(0, verify_value=False)
        await f.done_moving_to_value.write(1, verify_value=False)
        await self.update_status()

    async def wait_end(self) -> None:
        await self.done.wait()
        if self.outcome is not None:
            raise MoveEnded(self.outcome)

    async def follow(self) -> None:
        """Read the pending move's record until the move that ends the motion has ended."""
        while self.pending:
            await asyncio.sleep(POLL_MOVE_S)
            move_id = self.move_id
            if move_id is None:
                continue
            try:
                record = await self.client.move_status(move_id)
            except ConsoleError as exc:
                if self.link.lost:
                    await self.finish(f"the console was lost: {exc}", AlarmSeverity.INVALID_ALARM)
                continue
            status = record["status"]
            if status in (MoveStatus.QUEUED, MoveStatus.MOVING) or move_id != self.move_id:
                continue
            if status == MoveStatus.SUPERSEDED:
                continue  # a newer move of ours carries the motion on
            if status == MoveStatus.SETTLED:
                await self.finish(None, AlarmSeverity.NO_ALARM, record)
            elif status == MoveStatus.STOPPED:
                await self.finish(
                    f"move stopped: {record.get('reason')}", AlarmSeverity.MINOR_ALARM
                )
            else:
                await self.finish(
                    f"move {status}: {record.get('reason')}", AlarmSeverity.MAJOR_ALARM
                )

    async def finish(
        self, outcome: str | None, severity: AlarmSeverity, record: dict[str, Any] | None = None
    ) -> None:
        """The motion has ended: the position brought up to date, then DMOV 1, then every
        pending put completes (failed, with the alarm, if the move did not settle). A settled
        move's record gives the reading it settled at; else the console's state is read."""
        if not self.pending:
            return
        metrics = (record or {}).get("metrics") or {}
        if record is not None and metrics.get("final_error_nm") is not None:
            self.position_um = float(record["target_um"]) - float(metrics["final_error_nm"]) / 1e3
        elif not self.link.lost:
            try:
                state = await self.client.state()
                if state.get("position_um") is not None:
                    self.position_um = float(state["position_um"])
                await self.apply_state(state)
            except ConsoleError:
                pass
        status = AlarmStatus.NO_ALARM
        if outcome is not None:
            log.warning("%s%s: %s", self.link.prefix, self.axis, outcome)
            invalid = severity == AlarmSeverity.INVALID_ALARM
            status = AlarmStatus.COMM if invalid else AlarmStatus.STATE
            await self.set_alarm(status, severity)
        await self.post_position(force=True, alarm=(status, severity))
        self.outcome, self.outcome_severity = outcome, severity
        self.settled_hold = True
        self.pending = False
        self.ended_at = time.monotonic()
        f = self.f
        await f.motor_is_moving.write(0, verify_value=False)
        await f.done_moving_to_value.write(1, verify_value=False)
        await self.update_status()
        await asyncio.sleep(FLUSH_S)
        self.done.set()

    async def stop(self) -> None:
        """Halt and hold (any client may stop; never refused for the lease)."""
        await self.link.client.axis(self.axis).stop()

    # --- putters -------------------------------------------------------------------------
    @motor.putter  # type: ignore[no-redef]
    async def motor(self, instance: Any, value: float) -> float:
        f = self.f
        if f.set_use_switch.value == "Set":
            await self.calibrate(float(value))
            return float(value)
        spmg = f.stop_pause_move_go.value
        if spmg in ("Stop", "Pause"):
            return float(value)  # kept; a Pause moves there on Go
        await self.move_to(float(value))
        if spmg == "Move":
            await f.stop_pause_move_go.write("Pause", verify_value=False)
        return float(value)

    async def calibrate(self, user_value: float) -> None:
        f = self.f
        if f.offset_freeze_switch.value == "Frozen":
            raise MoveRefused(
                "SET with FOFF Frozen would redefine the console's own (absolute) position: "
                "refused; use FOFF Variable to change OFF instead"
            )
        self.refuse_if_read_only()
        if not math.isfinite(self.position_um):
            raise MoveRefused("no reading from the console: cannot set the position")
        await f.user_offset.write(user_value - self.position_um, verify_value=False)
        await self.offset_changed()

    async def offset_changed(self) -> None:
        f = self.f
        await self.apply_config(
            {
                "soft_min_um": f.dial_low_limit.value,
                "soft_max_um": f.dial_high_limit.value,
                "tolerance_nm": float(f.retry_deadband.value) * 1000.0,
            }
        )
        await self.motor.write(self.user(float(f.dial_desired_value.value)), verify_value=False)
        await self.post_position(force=True)


# --- field putters: `self` is the record's field group; its parent's group is the axis --------
def _axis(fields: Any) -> AxisRecord:
    group = fields.parent.group
    assert isinstance(group, AxisRecord)
    return group


@AxisRecord.motor.fields.stop.putter
async def _stop(fields: Any, instance: Any, value: int) -> int:
    if value:
        await _axis(fields).stop()
    return 0


@AxisRecord.motor.fields.stop_pause_move_go.putter
async def _spmg(fields: Any, instance: Any, value: str) -> str:
    axis = _axis(fields)
    if value in ("Stop", "Pause"):
        await axis.stop()
        if value == "Stop":
            await axis.motor.write(axis.user(axis.position_um), verify_value=False)
        return str(value)
    axis.refuse_if_read_only()
    target = float(axis.motor.value)
    if abs(axis.dial(target) - axis.position_um) > float(axis.f.retry_deadband.value):
        asyncio.create_task(_quietly(axis.move_to(target)))  # noqa: RUF006 - its end is posted
    return str(value)


async def _quietly(coro: Any) -> None:
    try:
        await coro
    except (MoveRefused, MoveEnded) as exc:
        log.warning("%s", exc)


async def _tweak(fields: Any, sign: float) -> None:
    axis = _axis(fields)
    target = float(axis.motor.value) + sign * float(fields.tweak_step_size.value)
    await axis.motor.write(target)  # through the .VAL putter: limits, supersede, completion


@AxisRecord.motor.fields.tweak_motor_forward.putter
async def _twf(fields: Any, instance: Any, value: int) -> int:
    if value:
        await _tweak(fields, 1.0)
    return 0


@AxisRecord.motor.fields.tweak_motor_reverse.putter
async def _twr(fields: Any, instance: Any, value: int) -> int:
    if value:
        await _tweak(fields, -1.0)
    return 0


async def _limits(fields: Any, **dial: float) -> None:
    axis = _axis(fields)
    axis.refuse_if_read_only()
    axis.refuse_if_lost()
    try:
        config = await axis.client.set_config(**dial)
    except ConsoleError as exc:
        raise MoveRefused(f"the console refused the limits: {exc}") from exc
    axis.config_at = time.monotonic()
    await axis.apply_config(config)
    await axis.update_status()


@AxisRecord.motor.fields.user_high_limit.putter
async def _hlm(fields: Any, instance: Any, value: float) -> Any:
    await _limits(fields, soft_max_um=_axis(fields).dial(float(value)))
    return SkipWrite  # apply_config wrote the value the console took


@AxisRecord.motor.fields.user_low_limit.putter
async def _llm(fields: Any, instance: Any, value: float) -> Any:
    await _limits(fields, soft_min_um=_axis(fields).dial(float(value)))
    return SkipWrite


@AxisRecord.motor.fields.dial_high_limit.putter
async def _dhlm(fields: Any, instance: Any, value: float) -> Any:
    await _limits(fields, soft_max_um=float(value))
    return SkipWrite


@AxisRecord.motor.fields.dial_low_limit.putter
async def _dllm(fields: Any, instance: Any, value: float) -> Any:
    await _limits(fields, soft_min_um=float(value))
    return SkipWrite


@AxisRecord.motor.fields.retry_deadband.putter
async def _rdbd(fields: Any, instance: Any, value: float) -> Any:
    axis = _axis(fields)
    axis.refuse_if_read_only()
    try:
        config = await axis.client.set_config(tolerance_nm=float(value) * 1000.0)
    except ConsoleError as exc:
        raise MoveRefused(f"the console refused the tolerance: {exc}") from exc
    await axis.apply_config(config)
    return SkipWrite


@AxisRecord.motor.fields.user_offset.putter
async def _off(fields: Any, instance: Any, value: float) -> float:
    axis = _axis(fields)
    axis.refuse_if_read_only()
    fields.user_offset._data["value"] = float(value)
    await axis.offset_changed()
    return float(value)


@AxisRecord.motor.fields.set_use_switch.putter
async def _set(fields: Any, instance: Any, value: str) -> str:
    """Set mode: a VAL put redefines the position, so VAL's control limits (which refuse a
    value outside the soft limits before any putter) are lifted until Use."""
    axis = _axis(fields)
    if value == "Set":
        axis.refuse_if_read_only()
        await axis.motor.write_metadata(lower_ctrl_limit=0.0, upper_ctrl_limit=0.0)
    else:
        fields.set_use_switch._data["value"] = "Use"
        await axis.offset_changed()  # the limits back, in user units
    return str(value)


@AxisRecord.motor.fields.user_direction.putter
async def _dir(fields: Any, instance: Any, value: str) -> str:
    if value != "Pos":
        raise MoveRefused("DIR Neg is not supported: user and dial positions run the same way")
    return str(value)


def _fixed(what: str) -> Any:
    async def refuse(fields: Any, instance: Any, value: Any) -> Any:
        if value == instance.value:
            return value
        raise MoveRefused(f"{what} is fixed: the console plans its own motion profile")

    return refuse


for _name, _what in (
    ("velocity", "VELO"),
    ("max_velocity", "VMAX"),
    ("base_velocity", "VBAS"),
    ("seconds_to_velocity", "ACCL"),
    ("motor_step_size", "MRES"),
):
    getattr(AxisRecord.motor.fields, _name).putter(_fixed(_what))


async def _no_home(fields: Any, instance: Any, value: int) -> int:
    if value:
        raise MoveRefused("the stage has no home switch: its sensor is absolute, no homing needed")
    return 0


AxisRecord.motor.fields.home_forward.putter(_no_home)
AxisRecord.motor.fields.home_reverse.putter(_no_home)
