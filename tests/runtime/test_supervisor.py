"""The supervisor's judgement of a late console, as it stands: a console that keeps falling
behind a board on its own clock faults before the loop is closed too late to be stable."""

from __future__ import annotations

from backend.hardware.stage import StageReading
from backend.runtime.commands import ServoConfig
from backend.runtime.supervisor import LATE_BATCH, LATE_STREAK, Supervisor


def test_one_late_exchange_is_no_fault_but_a_streak_of_them_is() -> None:
    supervisor = Supervisor(1e-3, 0.1)
    for batch in (40, 1, 1, 12, 3, 1):  # late now and then: what the horizon is for
        assert supervisor.check_batch(batch, active=True) is None
    problems = [supervisor.check_batch(LATE_BATCH + 3, active=True) for _ in range(LATE_STREAK)]
    assert all(p is None for p in problems[:-1])
    assert problems[-1] is not None and "keeps falling behind the board" in problems[-1]
    # At rest (nothing driven) the same lateness is no fault: the board holds zero drives.
    idle = Supervisor(1e-3, 0.1)
    assert all(idle.check_batch(LATE_BATCH + 3, active=False) is None for _ in range(50))


def _readings(depths: list[int]) -> list[StageReading]:
    return [
        StageReading(time_s=k * 1e-3, position_m=100e-6, plan_depth=d) for k, d in enumerate(depths)
    ]


def test_a_board_whose_replies_always_come_late_faults_within_0_15_s() -> None:
    config = ServoConfig.for_sensor(-10e-6, 490e-6)
    late = Supervisor(1e-3, 0.2)
    problems = [late.check_reading(r, config, active=True) for r in _readings([10] * 400)]
    first = next(k for k, p in enumerate(problems) if p is not None)
    assert first < 150, first
    assert "commands reach the board too late" in str(problems[first])
    # A short pause (20 ticks of predictions) is what the horizon is for.
    paused = Supervisor(1e-3, 0.2)
    depths = [0] * 300 + list(range(20)) + [0] * 300
    assert all(paused.check_reading(r, config, active=True) is None for r in _readings(depths))


def test_one_pause_the_plan_covers_is_no_fault_at_any_horizon_but_steady_lateness_is() -> None:
    """The stale-commands rule agrees with the horizon: one pause of nearly a whole horizon
    (the board played all but the last of its commands) passes, for the horizons a loop gets
    at real-time and at normal priority; a board whose every reply comes late still faults
    within one window."""
    config = ServoConfig.for_sensor(-10e-6, 490e-6)
    for horizon in (50, 100, 200):
        paused = Supervisor(1e-3, horizon * 1e-3, horizon)
        depths = [0] * 300 + list(range(horizon)) + [0] * 300
        problems = [paused.check_reading(r, config, active=True) for r in _readings(depths)]
        assert all(p is None for p in problems), (horizon, [p for p in problems if p][:1])
        late = Supervisor(1e-3, horizon * 1e-3, horizon)
        problems = [late.check_reading(r, config, active=True) for r in _readings([10] * 1000)]
        first = next(k for k, p in enumerate(problems) if p is not None)
        assert first < max(200, 3 * horizon), (horizon, first)  # within one window
