"""The servo of one axis driven tick by tick in simulated time, two ways:

- `Lockstep`: over the simulated stage, as scenarios run it;
- `BoardRun`: over the wire protocol to the emulator's board logic on its own (simulated) clock,
  in-process through a loopback transport, with the host made late on chosen ticks: the board
  plays one tick per millisecond whatever the console does, as a real board would.
Both are deterministic (fixed seeds, no wall clock)."""

from __future__ import annotations

import math
from collections.abc import Callable

from backend.control.model import NominalModel
from backend.hardware import protocol as pr
from backend.hardware.board import Board
from backend.hardware.device import DeviceStage
from backend.hardware.sim_stage import SimulatedStage
from backend.hardware.stage import Stage
from backend.hardware.transport import Transport
from backend.runtime import commands as cmd
from backend.runtime.servo import Servo
from backend.runtime.telemetry import TelemetryRing
from sim import SimStage, StageParams

SOFT_MIN_M, SOFT_MAX_M = -5e-6, 485e-6


class _Run:
    stage: Stage

    def __init__(self, stage: Stage, controller: str, capacity: int) -> None:
        self.ring = TelemetryRing(capacity)
        self.events: list[cmd.Event] = []
        config = cmd.ServoConfig(SOFT_MIN_M, SOFT_MAX_M, controller=controller)
        self.servo = Servo(stage, config, NominalModel.reference(), self.ring, self.events.append)
        n = stage.collect()
        self.servo.observe(stage.readings[n - 1])
        self._ids = 0

    def command(self, c: cmd.Command) -> None:
        self.servo.command(c)

    def move(self, target_m: float) -> str:
        self._ids += 1
        move_id = f"m{self._ids}"
        self.command(cmd.Move(move_id, target_m))
        return move_id

    def ended(self, move_id: str) -> cmd.MoveEnded | None:
        for e in self.events:
            if isinstance(e, cmd.MoveEnded) and e.move_id == move_id:
                return e
        return None

    def answer(self, cmd_id: int) -> cmd.Answer | None:
        for e in self.events:
            if isinstance(e, cmd.Answer) and e.cmd_id == cmd_id:
                return e
        return None

    def ask(self, make: Callable[[int], cmd.Command], ticks: int = 5) -> cmd.Answer:
        self._ids += 1
        cmd_id = 1000 + self._ids
        self.command(make(cmd_id))
        for _ in range(ticks):
            answer = self.answer(cmd_id)
            if answer is not None:
                return answer
            self.ticks(1)
        answer = self.answer(cmd_id)
        assert answer is not None, f"no answer in {ticks} ticks"
        return answer

    def reset(self) -> cmd.Answer:
        return self.ask(cmd.Reset)

    def configure(self, **changes: object) -> cmd.Answer:
        from dataclasses import replace

        new = replace(self.servo.config, **changes)  # type: ignore[arg-type]
        return self.ask(lambda cmd_id: cmd.Configure(cmd_id, new))

    def ticks(self, n: int) -> None:
        raise NotImplementedError

    def until(self, done: Callable[[Servo], bool], seconds: float, what: str) -> None:
        for _ in range(round(seconds * 1000)):
            if done(self.servo):
                return
            self.ticks(1)
        raise AssertionError(f"not {what} within {seconds} s: {self.servo.mode} {self.servo.fault}")

    def settle(self, target_m: float, seconds: float = 3.0) -> cmd.MoveEnded:
        move_id = self.move(target_m)
        self.until(lambda _s: self.ended(move_id) is not None, seconds, f"{move_id} ended")
        ended = self.ended(move_id)
        assert ended is not None
        return ended


class Lockstep(_Run):
    """The servo over SimulatedStage, one tick per step."""

    def __init__(
        self, start_m: float = 0.0, seed: int = 0, controller: str = "hybrid", plant: object = None
    ) -> None:
        params = plant if isinstance(plant, StageParams) else StageParams.reference()
        self.stage = SimulatedStage(params, seed=seed, initial_position_m=start_m)
        super().__init__(self.stage, controller, 1 << 18)

    def ticks(self, n: int) -> None:
        stage, servo, readings = self.stage, self.servo, self.stage.readings
        for _ in range(n):
            stage.collect()
            servo.tick(readings[0])
            stage.advance()


class Loopback(Transport):
    """The board's frames in-process: what is written is handled at once, the reply read."""

    url = "loopback://board"

    def __init__(self, board: Board) -> None:
        self.board = board
        self._out = bytearray()
        self._dec = pr.StreamDecoder()
        self.now = 0.0  # the board's wall clock, as the run sets it

    def open(self) -> None:
        self._out.clear()
        self._dec.clear()

    def close(self) -> None:
        pass

    def write(self, data: bytes | bytearray) -> None:
        self._dec.feed(bytes(data))
        while (frame := self._dec.next()) is not None:
            self._out += self.board.handle(frame, self.now)

    def read(self, timeout_s: float) -> bytes:
        data = bytes(self._out)
        self._out.clear()
        return data


class BoardRun(_Run):
    """The servo over DeviceStage to a realtime Board on a simulated wall clock: the board ends
    a tick each ms; the console exchanges `phase_s` into each tick (readings, then the plan,
    applied at once) unless `late(tick)` says the host is late then."""

    def __init__(
        self,
        start_m: float = 0.0,
        seed: int = 0,
        controller: str = "hybrid",
        late: Callable[[int], bool] = lambda _t: False,
        horizon_ticks: int = 50,
        phase_s: float = 0.3e-3,
    ) -> None:
        self.board = Board(StageParams.reference(), seed=seed, realtime=True, watchdog_s=math.inf)
        self.board.sim = SimStage(StageParams.reference(), seed=seed, initial_position_m=start_m)
        self.board.sim.advance(0.0)
        self.board._sample()
        self.transport = Loopback(self.board)
        self.stage = DeviceStage(self.transport, horizon_ticks=horizon_ticks)
        self.late = late
        self.tick = 0
        self.phase_s = phase_s  # how far into each tick the console exchanges
        self.board.poll(0.0)  # the board's clock starts
        super().__init__(self.stage, controller, 1 << 18)

    def ticks(self, n: int) -> None:
        stage, servo, readings = self.stage, self.servo, self.stage.readings
        for _ in range(n):
            self.tick += 1
            now = self.tick * 1e-3 + self.phase_s
            self.board.poll(now)  # the ticks that ended by now, on the board's own clock
            self.transport.now = now
            if self.late(self.tick):
                continue
            stage.refresh()
            count = stage.collect()
            for i in range(count):
                servo.tick(readings[i], i == count - 1)
            if count == 0:
                servo.resend()
            stage.advance()
