"""A table resting beyond the sensor's range (pushed there by hand, or found there at power-up):
the console faults, and Reset brings it back inside the soft limits and holds it there."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest

from backend.hardware.sim_stage import SimulatedStage
from backend.runtime import commands as cmd
from backend.runtime.loop import ControlLoop, LoopConfig

pytestmark = pytest.mark.timeout(60)
SOFT_MIN_M, SOFT_MAX_M = -5e-6, 485e-6


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"not {what} within {timeout_s} s"
        time.sleep(0.005)


@pytest.fixture
def loop_at() -> Iterator[Callable[[float], ControlLoop]]:
    loops: list[ControlLoop] = []

    def start(position_m: float) -> ControlLoop:
        loop = ControlLoop(
            SimulatedStage(seed=3, initial_position_m=position_m),
            LoopConfig(SOFT_MIN_M, SOFT_MAX_M),
        )
        loop.start()
        loops.append(loop)
        return loop

    yield start
    for loop in loops:
        loop.stop()


@pytest.mark.parametrize(("start_m", "end_m"), [(495e-6, SOFT_MAX_M), (-14e-6, SOFT_MIN_M)])
def test_reset_beyond_the_sensor_range_jogs_back_and_holds_inside_the_soft_limits(
    loop_at: Callable[[float], ControlLoop], start_m: float, end_m: float
) -> None:
    loop = loop_at(start_m)
    wait_for(lambda: loop.snapshot.mode == "fault", 5, "in fault")
    assert "sensor out of range" in (loop.snapshot.fault or "")
    assert loop.snapshot.vcm_voltage_v == 0.0

    loop.submit(cmd.Reset("operator"))
    wait_for(lambda: loop.snapshot.mode == "jogging", 5, "jogging back")
    wait_for(lambda: loop.snapshot.mode == "holding", 10, "holding")
    s = loop.snapshot
    assert s.fault is None
    # Halted where it could stop once back in range: inside the soft limits, near the end it
    # came from, and held there (in position) to 10 nm.
    assert SOFT_MIN_M * 1e6 - 0.01 <= s.position_um <= SOFT_MAX_M * 1e6 + 0.01, s
    assert abs(s.position_um - end_m * 1e6) <= 30.0, s
    assert s.in_position and abs(s.error_nm) <= 10.0, s
    true_um = loop.stage.true_position_m() * 1e6  # type: ignore[operator]
    assert SOFT_MIN_M * 1e6 - 0.05 <= true_um <= SOFT_MAX_M * 1e6 + 0.05


def test_a_table_that_cannot_come_back_ends_the_recovery_in_fault(
    loop_at: Callable[[float], ControlLoop],
) -> None:
    loop = loop_at(495e-6)
    stage = loop.stage
    assert isinstance(stage, SimulatedStage)
    wait_for(lambda: loop.snapshot.mode == "fault", 5, "in fault")
    stage.scale_friction(30.0)  # jammed: the recovery jog cannot move it
    loop.submit(cmd.Reset("operator"))
    wait_for(lambda: loop.snapshot.mode == "jogging", 5, "jogging back")
    wait_for(lambda: loop.snapshot.mode == "fault", 10, "in fault again")
    assert loop.snapshot.vcm_voltage_v == 0.0
    fault = loop.snapshot.fault or ""
    assert fault.startswith(("recovery failed", "table stuck")), fault
