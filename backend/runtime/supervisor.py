"""The safety checks of one axis, on each reading and on the motion: what a board cannot flag.

Each check returns the fault's text, or None. The texts name the quantity and its limit, since
an operator reads them on the page and in the audit log.
"""

from __future__ import annotations

import math

from backend.control.controller import Controller
from backend.hardware.stage import StageReading
from backend.records import Mode
from backend.runtime.commands import ServoConfig

STUCK_TRAVEL_M = 5e-6  # a following-error fault after less travel than this: the table is stuck
# A board on its own clock plays predictions while the console is late. Now and then that is
# what the horizon is for; most of the time it means the host or the link cannot keep up, and
# the loop is closed too late to be stable. Judged over a window (an exponential average) of
# at least STALE_WINDOW_S and STALE_WINDOWS_PER_HORIZON horizons: one pause that the plan
# covers, however long, is no fault (a pause of a whole horizon fills 1 - exp(-1/3) = 28 % of
# such a window), so the rule never fires before the plan would have run out; a console late
# over and over is one. (With a fixed 0.2 s window a 100 ms horizon's pauses tripped it, and a
# plan's first 15 ms follow the reference and then let the coil current fall to zero, so a
# table the console does not see coasts to rest, backend.control.rough.BLIND_TRACK_TICKS.)
# Predictions up to 8 ticks old are played well inside those 15 ms: on a 2-core VM an idle
# console drove the emulator over TCP playing predictions over 3 ticks old 15-20 % of the
# time (the emulator's replies: p99 3.5 ms), and 56-74 % with the console frozen 30 ms every
# 150 ms, while every move settled: the rule of 3 ticks for 35 % faulted those moves. Replies
# always 10 ms late (the loop closed too late to be stable) still fault within 0.25 s.
STALE_DEPTH_TICKS = 8
STALE_SHARE = 0.5
STALE_WINDOW_S = 0.2
STALE_WINDOWS_PER_HORIZON = 3.0
# An exchange that brings several readings means the console was late; now and then is what the
# horizon is for, many exchanges in a row mean it cannot keep up at all. Three in a row (of at
# most 14 readings each) faulted about once in ten minutes of a busy 2-core VM; a plan played
# blind for longer than 15 ms coasts the table to rest (backend.control.rough.BLIND_TRACK_TICKS),
# so a run of late exchanges is no danger, and a console that is always late trips the
# stale-commands check above first.
LATE_BATCH = 5
LATE_STREAK = 10


class Supervisor:
    __slots__ = (
        "_gap_limit_s",
        "_late_streak",
        "_prev_gap_s",
        "_prev_t",
        "_stale",
        "_stale_decay",
        "_tick_s",
        "_x1",
        "_x2",
        "stale_window_s",
    )

    def __init__(self, tick_s: float, gap_limit_s: float, horizon_ticks: int = 1) -> None:
        self._tick_s = tick_s
        self._gap_limit_s = gap_limit_s  # readings further apart than this: readings were lost
        self.stale_window_s = max(
            STALE_WINDOW_S, STALE_WINDOWS_PER_HORIZON * horizon_ticks * tick_s
        )
        self._stale_decay = math.exp(-tick_s / self.stale_window_s)
        self.forget()

    def forget(self) -> None:
        """After a reset or a restart: no history to compare the next readings with."""
        self._x1 = self._x2 = math.nan  # the two previous position readings
        self._prev_t = math.inf
        self._prev_gap_s = math.nan
        self._stale = 0.0
        self._late_streak = 0

    @property
    def late_streak(self) -> int:
        return self._late_streak

    def check_batch(self, readings: int, active: bool) -> str | None:
        """The number of readings the last exchange brought (1: on time)."""
        self._late_streak = self._late_streak + 1 if readings > LATE_BATCH else 0
        if active and self._late_streak >= LATE_STREAK:
            return (
                f"the console keeps falling behind the board: {LATE_STREAK} exchanges in a row "
                f"each brought more than {LATE_BATCH} ticks of readings (the host or the link "
                "is too slow for a board on its own clock)"
            )
        return None

    def check_reading(self, r: StageReading, config: ServoConfig, active: bool) -> str | None:
        """Gaps between readings and sensor plausibility (both only matter while driving)."""
        gap = r.time_s - self._prev_t
        self._prev_t = r.time_s
        # The change of slope between the last two sample intervals, scaled to one tick (the
        # second difference when samples are a tick apart). NaN, so no alarm, until three
        # readings are in.
        x0, x1, x2 = r.position_m, self._x1, self._x2
        self._x1, self._x2 = x0, x1
        g12 = self._prev_gap_s
        self._prev_gap_s = gap
        d = self._stale_decay
        self._stale = d * self._stale + (1.0 - d) * (r.plan_depth > STALE_DEPTH_TICKS)
        if not active:
            return None
        if self._stale > STALE_SHARE:
            return (
                f"commands reach the board too late: for more than {STALE_SHARE:.0%} of the "
                f"last {self.stale_window_s:g} s it played predictions over {STALE_DEPTH_TICKS} "
                "ticks "
                "old (the host or the link is too slow for a board on its own clock)"
            )
        if gap > self._gap_limit_s:
            return (
                f"readings missing: {gap * 1e3:.1f} ms between two samples of the stage "
                f"(limit {self._gap_limit_s * 1e3:g} ms)"
            )
        if gap > 0.0 < g12:
            jump = abs((x0 - x1) / gap - (x1 - x2) / g12) * self._tick_s
            if jump > config.sensor_jump_m:
                return (
                    f"sensor implausible: its reading jumped {jump * 1e6:.1f} um in "
                    f"{self._tick_s * 1e3:g} ms (limit {config.sensor_jump_m * 1e6:g} um)"
                )
        return None

    @staticmethod
    def check_motion(
        ctrl: Controller,
        position_m: float,
        config: ServoConfig,
        start_m: float,
        elapsed_s: float,
        move_id: str | None,
        following: bool = True,
    ) -> str | None:
        """The controller's view of the motion: a stuck table, the following error, the move's
        timeout (stage time since the move began)."""
        if ctrl.stalled:
            return (
                f"table stuck: no motion at {ctrl.breakaway_force_n:.1f} N of thrust, "
                "twice the static friction expected"
            )
        lag = abs(ctrl.reference_m - position_m)
        if following and ctrl.mode == Mode.ROUGH and lag > config.following_error_m:
            limit = f"following error above {config.following_error_m * 1e6:g} um"
            moved_m = abs(position_m - start_m) if math.isfinite(start_m) else math.inf
            if moved_m < STUCK_TRAVEL_M:
                return (
                    f"table stuck: no motion ({moved_m * 1e6:.2f} um since the move began), {limit}"
                )
            return limit
        if move_id is not None and elapsed_s > config.move_timeout_s:
            return f"move {move_id} did not finish within {config.move_timeout_s:g} s"
        return None
