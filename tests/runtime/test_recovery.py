"""A table resting beyond the sensor's range (pushed there by hand, or found there at power-up):
the servo faults, and Reset brings it back inside the soft limits and holds it there. The servo
runs in lockstep over the simulated stage here, as scenarios run it: no clock, no thread."""

from __future__ import annotations

import pytest

from backend.records import Mode
from tests.runtime.harness import SOFT_MAX_M, SOFT_MIN_M, Lockstep


@pytest.mark.parametrize(("start_m", "end_m"), [(495e-6, SOFT_MAX_M), (-14e-6, SOFT_MIN_M)])
def test_reset_beyond_the_sensor_range_jogs_back_and_holds_inside_the_soft_limits(
    start_m: float, end_m: float
) -> None:
    run = Lockstep(start_m=start_m, seed=3)
    run.ticks(5)
    assert run.servo.mode == Mode.FAULT
    assert "sensor out of range" in (run.servo.fault or "")
    assert run.stage.vcm_voltage_v == 0.0

    answer = run.reset()
    assert answer.ok and answer.mode == Mode.JOGGING, answer
    run.until(lambda s: s.mode == Mode.HOLDING, 10.0, "holding")
    run.ticks(300)  # held there
    s = run.servo
    assert s.fault is None and s.mode == Mode.HOLDING
    # Halted where it could stop once back in range: inside the soft limits, near the end it
    # came from, and held there (in position) to 10 nm.
    assert SOFT_MIN_M - 0.01e-6 <= s.position_m <= SOFT_MAX_M + 0.01e-6
    assert abs(s.position_m - end_m) <= 30e-6
    assert s.in_position and abs(s.error_m) <= 10e-9
    assert SOFT_MIN_M - 0.05e-6 <= run.stage.true_position_m <= SOFT_MAX_M + 0.05e-6


def test_a_table_that_cannot_come_back_ends_the_recovery_in_fault() -> None:
    run = Lockstep(start_m=495e-6, seed=3)
    run.ticks(5)
    assert run.servo.mode == Mode.FAULT
    run.stage.scale_friction(30.0)  # jammed: the recovery jog cannot move it
    assert run.reset().mode == Mode.JOGGING
    run.until(lambda s: s.mode == Mode.FAULT, 10.0, "in fault again")
    assert run.stage.vcm_voltage_v == 0.0
    fault = run.servo.fault or ""
    assert fault.startswith(("recovery failed", "table stuck")), fault
