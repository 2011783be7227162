"""The simulator's own failures, apart from the integrator so that code which only names them
(the stage adapter, its callers) does not load the compiled physics."""

from __future__ import annotations

from typing import Any


class PulseBusyError(RuntimeError):
    """A PZT pulse was fired while the previous one is still on."""


class SimulatorStalled(RuntimeError):  # noqa: N818 - a named fault, as users see it
    """The integrator spent its step budget without reaching the end of an advance: a defect
    of the simulator, never of the plant. `replay` is the state before that advance, as plain
    data (`SimStage.from_replay(replay).advance(replay["duration_s"])` repeats it)."""

    def __init__(self, message: str, replay: dict[str, Any]) -> None:
        super().__init__(message)
        self.replay = replay
