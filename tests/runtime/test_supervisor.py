"""The supervisor's judgement of a late console: a hiccup the horizon covers is no fault, a
console that stays behind is one."""

from __future__ import annotations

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
