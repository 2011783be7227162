"""The loop process's tick, without a server: its doorbells and its pipe, read in the order the
loop reads them, over the simulated stage and real shared memory and pipes."""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path

import pytest

from backend.control.model import NominalModel
from backend.hardware import rtsched
from backend.hardware.sim_stage import SimulatedStage
from backend.records import Mode
from backend.runtime import commands as cmd
from backend.runtime.axis import Axis
from backend.runtime.servo import Servo
from backend.runtime.shared import READ_PATIENCE_S, AxisShared, S
from backend.runtime.worker import LoopSpec, Ready, StageSpec, _Clock, _Outbox


@dataclass
class Loop:
    clock: _Clock
    shared: AxisShared
    commands: Connection  # the server's end of the command pipe
    events: Connection  # the server's end of the event pipe

    def tick(self) -> None:
        """One exchange as the loop's clock makes it, without the wall clock."""
        clock, stage, servo = self.clock, self.clock.stage, self.clock.servo
        assert clock._inbox()
        stage.refresh()
        n = stage.collect()
        for i in range(n):
            servo.tick(stage.readings[i], i == n - 1)
        stage.advance()

    def received(self) -> list[object]:
        out = []
        while self.events.poll(0):
            out.append(self.events.recv()[1])
        return out

    def ended(self, move_id: str) -> cmd.MoveEnded:
        found = [e for e in self.received() if isinstance(e, cmd.MoveEnded)]
        found = [e for e in found if e.move_id == move_id]
        assert len(found) == 1, found
        return found[0]


@pytest.fixture
def loop() -> Iterator[Loop]:
    shared = AxisShared.create("worker-test")
    stage = SimulatedStage(seed=0, initial_position_m=100e-6)
    config = cmd.ServoConfig.for_sensor(-10e-6, 490e-6)
    commands_rx, commands_tx = mp.Pipe(duplex=False)
    events_rx, events_tx = mp.Pipe(duplex=False)
    outbox = _Outbox(events_tx)
    servo = Servo(stage, config, NominalModel.reference(), shared.ring, outbox.put, None)
    servo.observe(stage.readings[stage.collect() - 1])
    spec = LoopSpec("x", StageSpec(), config, shared.path)
    clock = _Clock(stage, servo, shared, commands_rx, outbox, spec, [True])
    try:
        for _ in range(20):
            Loop(clock, shared, commands_tx, events_rx).tick()
        yield Loop(clock, shared, commands_tx, events_rx)
    finally:
        stage.close()
        shared.close()


def test_a_stop_rung_after_a_move_was_sent_ends_it_though_both_arrive_in_one_tick(
    loop: Loop,
) -> None:
    """The server sends the move (down the pipe), then a Stop rings the doorbell; the loop,
    which reads the doorbell first, sees both in the same tick. The move must not run."""
    at = loop.clock.servo.position_m
    loop.commands.send(cmd.Move("m1", 300e-6, 0.0, loop.shared.stop_rung))
    loop.shared.ring_stop()
    for _ in range(50):
        loop.tick()
    ended = loop.ended("m1")
    assert ended.status == "stopped", ended
    servo = loop.clock.servo
    assert servo.mode in (Mode.IDLE, Mode.HOLDING), servo.mode
    assert abs(servo.position_m - at) < 0.1e-6  # the table stayed where the Stop found it


def test_a_coordinated_move_sent_before_a_stop_in_the_same_tick_never_starts(
    loop: Loop,
) -> None:
    loop.commands.send(cmd.Move("m1", 300e-6, 1.0, loop.shared.stop_rung))  # due long ago
    loop.shared.ring_stop()
    loop.tick()
    assert loop.ended("m1").status == "stopped"
    assert not loop.clock.timed


def test_a_move_sent_after_the_stop_runs(loop: Loop) -> None:
    loop.shared.ring_stop()
    loop.commands.send(cmd.Move("m2", 110e-6, 0.0, loop.shared.stop_rung))
    for _ in range(400):
        loop.tick()
    assert loop.ended("m2").status == "settled"


def test_a_jog_sent_before_a_stop_in_the_same_tick_never_starts(loop: Loop) -> None:
    at = loop.clock.servo.position_m
    loop.commands.send(cmd.JogVelocity(200e-6, loop.shared.stop_rung))
    loop.shared.ring_stop()
    for _ in range(100):
        loop.tick()
    assert loop.clock.servo.mode is not Mode.JOGGING
    assert abs(loop.clock.servo.position_m - at) < 0.1e-6


def test_a_loop_killed_in_the_middle_of_a_write_leaves_its_replacement_readable() -> None:
    """SIGKILL mid-write left the block's version odd; the next loop's writes then came out
    even while under way, and a state read right after the restart had mode fault with no
    fault text (1 run in 13 of the loop-safety tests with two CPU hogs)."""
    shared = AxisShared.create("worker-torn")
    try:
        block = shared.begin_write()  # the killed loop's last whole sample, read by the console
        block[S.MODE] = Mode.ROUGH.code
        shared.write_text(None)
        shared.end_write()
        assert shared.read().mode is Mode.ROUGH
        block = shared.begin_write()  # then one begun, never ended
        reason = "control loop process killed by SIGKILL"
        block = shared.begin_write()  # its replacement, latched
        block[S.MODE] = Mode.FAULT.code
        half = shared.read()  # mid-write: the copy before, never this one half done
        assert (half.mode, half.fault) != (Mode.FAULT, None), half
        shared.write_text(reason)
        shared.end_write()
        started = time.monotonic()
        view = shared.read()
        assert (view.mode, view.fault) == (Mode.FAULT, reason)
        assert time.monotonic() - started < READ_PATIENCE_S / 2, "the read waited for a writer"
    finally:
        shared.close()


def test_a_replacement_loop_shows_its_latched_fault_before_it_says_it_runs() -> None:
    """The console, told Ready, stops saying the loop was lost and reads the shared block: a
    replacement's latched fault must be there by then, not the killed loop's last sample (mode
    rough: the state a test read with two CPU hogs running)."""
    shared = AxisShared.create("worker-ready")
    stage = SimulatedStage(seed=0, initial_position_m=100e-6)
    try:
        block = shared.begin_write()  # the killed loop's last sample: a move under way
        block[S.MODE] = Mode.ROUGH.code
        block[S.PID] = 1
        shared.end_write()
        reason = "control loop process killed by SIGKILL"
        config = cmd.ServoConfig.for_sensor(-10e-6, 490e-6)
        commands_rx, _commands_tx = mp.Pipe(duplex=False)
        _events_rx, events_tx = mp.Pipe(duplex=False)
        seen: list[tuple[Mode, str | None]] = []

        class Told(_Outbox):
            def put(self, event: object) -> None:
                if isinstance(event, Ready):
                    view = shared.read()
                    seen.append((view.mode, view.fault))
                super().put(event)

        outbox = Told(events_tx)
        servo = Servo(stage, config, NominalModel.reference(), shared.ring, outbox.put, reason)
        spec = LoopSpec("x", StageSpec(), config, shared.path, fault=reason)
        running = [False]  # Ready, then out: the first tick is not needed
        _Clock(stage, servo, shared, commands_rx, outbox, spec, running).run(
            rtsched.make_realtime(None)
        )
        assert seen == [(Mode.FAULT, reason)]
    finally:
        stage.close()
        shared.close()


def test_the_loop_process_gets_one_blas_thread_and_the_server_keeps_its_own_setting(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A loop at real-time priority never waits on a BLAS pool, so its process starts with one
    BLAS thread; the server that started it keeps the user's setting (it used to be replaced
    in the server's own environment on every loop start)."""
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "4")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    axis = Axis("x", StageSpec(), cmd.ServoConfig(-5e-6, 485e-6), (-10e-6, 490e-6), None)
    axis.start()
    try:
        environ = Path(f"/proc/{axis.loop.pid}/environ").read_bytes().split(b"\0")
        assert b"OPENBLAS_NUM_THREADS=1" in environ and b"OMP_NUM_THREADS=1" in environ
        assert os.environ["OPENBLAS_NUM_THREADS"] == "4" and "OMP_NUM_THREADS" not in os.environ
    finally:
        axis.close()
