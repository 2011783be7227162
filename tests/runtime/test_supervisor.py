"""The supervisor's judgement of a late console: a hiccup the horizon covers is no fault, a
console that stays behind is one."""

from __future__ import annotations

from backend.hardware.stage import StageReading
from backend.runtime.commands import ServoConfig
from backend.runtime.supervisor import LATE_FOR_TICKS, Supervisor


def test_a_hiccup_caught_up_over_a_few_exchanges_is_no_fault() -> None:
    supervisor = Supervisor(1e-3, 0.1)
    # A 40 ms pause of the host (seen in a 10-minute bench on a busy 2-core VM): the next
    # exchanges bring 14, 14 and 12 readings, then the console is on time again.
    for batch in (14, 14, 12, 1, 1, 14, 14, 12, 1):
        assert supervisor.check_batch(batch, active=True) is None


def test_a_console_that_stays_behind_at_every_exchange_faults_naming_it() -> None:
    supervisor = Supervisor(1e-3, 0.1)
    problems = [supervisor.check_batch(8, active=True) for _ in range(LATE_FOR_TICKS // 8 + 1)]
    assert all(p is None for p in problems[:-1])
    assert problems[-1] is not None and "keeps falling behind the board" in problems[-1]
    # At rest (nothing driven) the same lateness is no fault: the board holds zero drives.
    idle = Supervisor(1e-3, 0.1)
    assert all(idle.check_batch(8, active=False) is None for _ in range(50))


def _readings(depths: list[int]) -> list[StageReading]:
    return [
        StageReading(time_s=k * 1e-3, position_m=100e-6, plan_depth=d) for k, d in enumerate(depths)
    ]


def test_one_pause_as_long_as_the_horizon_is_no_fault_but_late_replies_are() -> None:
    config = ServoConfig.for_sensor(-10e-6, 490e-6)
    # The board played 100 ticks of predictions (a 100 ms pause of the host), then the console
    # is on time again: no fault, though it is more than STALE_SHARE of a 0.2 s window.
    paused = Supervisor(1e-3, 0.2)
    depths = [0] * 300 + list(range(100)) + [0] * 300
    assert all(paused.check_reading(r, config, active=True) is None for r in _readings(depths))
    # Every reply 10 ms late: the board always plays predictions 10 ticks old.
    late = Supervisor(1e-3, 0.2)
    problems = [late.check_reading(r, config, active=True) for r in _readings([10] * 400)]
    first = next(k for k, p in enumerate(problems) if p is not None)
    assert 100 < first < 300, first  # within 0.3 s
    assert "commands reach the board too late" in str(problems[first])
