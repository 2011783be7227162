"""The stage emulator as a real subprocess (`piezo-console emulator`), and a console's axis
(its loop process on a DeviceStage) connected to it over loopback TCP or the emulator's pty."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from backend.benchmarks.harness import Emulator, stopping
from backend.hardware.stage import DrivePlan, Stage, StageReading
from backend.records import Mode
from backend.runtime.axis import Axis, MoveRecord
from backend.runtime.commands import ServoConfig
from backend.runtime.shared import StateView
from backend.runtime.telemetry import TelemetryRing
from backend.runtime.worker import StageSpec
from tests.api.conftest import start_server  # noqa: F401 - the console server fixture


@pytest.fixture
def start_emulator() -> Iterator[Callable[..., Emulator]]:
    with stopping(Emulator) as start:
        yield start


@pytest.fixture(params=["tcp", "serial"])
def link(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"not {what} within {timeout_s} s")
        time.sleep(0.005)


class Console:
    """One axis of the console on a board (its loop process, as the server runs it), without
    the HTTP layer."""

    def __init__(self, url: str, rt_priority: int | None = 50, **config: float) -> None:
        self.axis = Axis(
            "x",
            StageSpec(url=url),
            ServoConfig(-5e-6, 485e-6, **config),
            (-10e-6, 490e-6),
            rt_priority=rt_priority,
        )
        self.axis.start()

    @property
    def state(self) -> StateView:
        return self.axis.state()

    @property
    def mode(self) -> str:
        return str(self.axis.state().mode)

    @property
    def ring(self) -> TelemetryRing:
        return self.axis.ring

    def move(self, target_m: float) -> MoveRecord:
        return self.axis.move(target_m, "test")

    def settle(self, target_m: float) -> MoveRecord:
        record = self.move(target_m)
        wait_for(lambda: record.finished, 20, "finished")
        assert record.status == "settled", f"{record}\n{self.timing()}"
        return record

    def timing(self) -> str:
        """How the host kept time for this axis, last in a failure's message (CI shows a
        failure's head and tail): the loop's priority and lateness, the plan depths played."""
        state, link, ready = self.axis.state(), self.axis.link or {}, self.axis.ready
        depths = link.get("horizon_depths") or {}
        played = sum(depths.values()) or 1
        beyond = {n: sum(v for k, v in depths.items() if k > n) / played for n in (3, 8)}
        lags = self.axis.shared.lags()
        lag = f"{np.percentile(lags, 99) * 1e3:.2f}" if lags.size else "-"
        return (
            f"host: loop {ready.realtime_text if ready else '-'}; lateness p99 {lag} ms, "
            f"overruns {state.overruns}, max batch {state.max_batch}; plans played over 3 "
            f"ticks old {beyond[3]:.1%}, over 8 {beyond[8]:.1%}, deepest "
            f"{max(depths, default=0)}; link rtt p99 {link.get('rtt_p99_ms', math.nan):.2f} ms"
        )

    def link(self) -> dict[str, Any]:
        """The board's link counters, as the loop last sent them (every 0.5 s)."""
        time.sleep(0.6)
        assert self.axis.link is not None
        return self.axis.link

    def close(self) -> None:
        self.axis.close()

    def first_fault_tick(self, since_seq: int) -> tuple[int, dict[str, float]]:
        """(index, the next sample) of the first fault sample after since_seq."""
        _, cols = self.ring.read(since_seq)
        faulted = (cols["mode"] == Mode.FAULT.code).nonzero()[0]
        assert faulted.size, "no fault sample"
        i = int(faulted[0])
        assert i + 1 < len(cols["mode"]), "no sample after the fault yet"
        return i, {k: float(v[i + 1]) for k, v in cols.items()}


@pytest.fixture
def console() -> Iterator[Callable[..., Console]]:
    made: list[Console] = []

    def make(url: str, rt_priority: int | None = 50, **config: float) -> Console:
        c = Console(url, rt_priority, **config)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def drive(stage: Stage, volts: float, ticks: int, plan: DrivePlan | None = None) -> StageReading:
    """Hold the VCM at `volts` for `ticks` exchanges (one tick each in lockstep); the newest
    reading after them."""
    plan = plan or DrivePlan()
    plan.vcm_v[: stage.horizon_ticks] = volts
    plan.count = stage.horizon_ticks
    newest = stage.readings[0]
    for _ in range(ticks):
        stage.send(plan)
        stage.advance()
        n = stage.collect()
        if n:
            newest = stage.readings[n - 1]
    return newest
