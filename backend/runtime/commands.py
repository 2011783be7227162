"""What the console tells an axis's servo, and what the servo tells back.

Commands are validated before they are sent; the servo only acts on them (and refuses, with a
reason, what its state does not allow). Events report a move's start and end and answer the
commands that wait for an answer (reset, configuration). Plain frozen dataclasses: they cross
the pipe to the loop process as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from backend.hardware.stage import MAX_HORIZON_TICKS, TICK_S
from backend.records import Mode, MoveStatus

LIMIT_SLACK_M = 1e-12  # limits are compared to the picometre: float noise is not a violation
SOFT_MARGIN_M = 5e-6  # default soft limits: the sensor's range less 5 um at each end


@dataclass(frozen=True, slots=True)
class Limit:
    """The range a setting may take, in the unit its name ends with."""

    low: float
    high: float
    unit: str

    def problem(self, key: str, value: float) -> str | None:
        """None if allowed, else the error naming the key and the range."""
        if self.low <= value <= self.high:
            return None
        return f"{key} must be {self.low:g}..{self.high:g} {self.unit}, got {value:g}"


# The one table of an axis's settings' ranges (soft limits: the sensor's range instead). The
# config file's loader, the API's request models and the page (which reads them from the API)
# all take them from here; they once disagreed (a console.toml with move_timeout_s = 300 loaded,
# and then the page refused every Apply).
SETTING_LIMITS: dict[str, Limit] = {
    "tolerance_nm": Limit(1.0, 10_000.0, "nm"),
    "move_timeout_s": Limit(0.1, 600.0, "s"),
    "following_error_um": Limit(1.0, 1000.0, "um"),
}
# A board's command horizon (console.toml's horizon_ms, serve's --horizon-ms): a plan a tick
# long at least, the longest a board takes at most.
HORIZON_MS = Limit(1, MAX_HORIZON_TICKS * TICK_S * 1e3, "ms")
JOG_SPEED_UM_S = Limit(-5000.0, 5000.0, "um/s")  # a continuous jog, either way


@dataclass(frozen=True, slots=True)
class ServoConfig:
    """An axis's limits and choices, in SI units. The servo applies a new one at a tick."""

    soft_min_m: float
    soft_max_m: float
    tolerance_m: float = 10e-9
    move_timeout_s: float = 5.0
    following_error_m: float = 200e-6
    controller: str = "hybrid"
    # The largest change of the sensor's 1 ms slope the table can make: full VCM force and a
    # 150 V PZT impact stay well below it; a noisy or spiking sensor goes above.
    sensor_jump_m: float = 20e-6

    @classmethod
    def for_sensor(cls, sensor_min_m: float, sensor_max_m: float, **choices: Any) -> ServoConfig:
        """The default configuration of an axis whose sensor reads this range."""
        return cls(sensor_min_m + SOFT_MARGIN_M, sensor_max_m - SOFT_MARGIN_M, **choices)

    def within(self, position_m: float) -> bool:
        """Inside the soft limits (to the picometre: 485 um is inside 490 um less 5 um)."""
        return (
            math.isfinite(position_m)
            and self.soft_min_m - LIMIT_SLACK_M <= position_m <= self.soft_max_m + LIMIT_SLACK_M
        )


@dataclass(frozen=True, slots=True)
class Move:
    move_id: str
    target_m: float
    # A coordinated move starts at the tick whose deadline (time.monotonic) reaches this, on
    # every axis alike; 0: at once.
    start_mono: float = 0.0
    # How many Stops the server had rung for this axis when it sent the move (None: no server,
    # as in a scenario). A Stop rung after it ends the move even when the loop reads both in
    # the same tick (it reads the doorbells before the pipe).
    stops_before: int | None = None


@dataclass(frozen=True, slots=True)
class JogVelocity:
    velocity_m_s: float
    stops_before: int | None = None  # as Move's: a Stop rung after it ends it unstarted


@dataclass(frozen=True, slots=True)
class JogStop:
    pass


@dataclass(frozen=True, slots=True)
class Stop:
    pass


@dataclass(frozen=True, slots=True)
class Estop:
    pass


@dataclass(frozen=True, slots=True)
class Reset:
    cmd_id: int


@dataclass(frozen=True, slots=True)
class Configure:
    cmd_id: int
    config: ServoConfig


@dataclass(frozen=True, slots=True)
class InjectFault:
    fault: str


@dataclass(frozen=True, slots=True)
class ClearFaults:
    pass


@dataclass(frozen=True, slots=True)
class Shutdown:
    pass


@dataclass(frozen=True, slots=True)
class RunExperiment:
    """One experiment of commissioning (`backend.control.commissioning.experiment`), at rest
    only; answered by ExperimentEnded."""

    cmd_id: int
    kind: str
    args: tuple[float, ...] = ()


@dataclass(frozen=True, slots=True)
class UseModel:
    """Build the controller on this model of the stage from now on (at rest only)."""

    cmd_id: int
    model: Any  # a NominalModel (commands know no controller types)


Command = (
    Move
    | JogVelocity
    | JogStop
    | Stop
    | Estop
    | Reset
    | Configure
    | InjectFault
    | ClearFaults
    | Shutdown
    | RunExperiment
    | UseModel
)


# --- events -----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class MoveStarted:
    move_id: str
    start_m: float
    start_seq: int
    stage_s: float


@dataclass(frozen=True, slots=True)
class MoveReleased:
    """A timed move went to the servo at the tick due at due_mono (time.monotonic)."""

    move_id: str
    due_mono: float


@dataclass(frozen=True, slots=True)
class MoveEnded:
    move_id: str
    status: MoveStatus  # how it ended
    reason: str | None
    end_seq: int
    stage_s: float


@dataclass(frozen=True, slots=True)
class Answer:
    """The servo's answer to a command that waits for one."""

    cmd_id: int
    ok: bool
    reason: str | None = None
    mode: Mode = Mode.IDLE


@dataclass(frozen=True, slots=True)
class Faulted:
    reason: str
    stage_s: float


@dataclass(frozen=True, slots=True)
class ExperimentEnded:
    """An experiment's measurements (`result`), or why it did not run or was stopped, with the
    drives at zero."""

    cmd_id: int
    result: dict[str, Any] | None
    stopped: str | None
    stage_s: float


Event = MoveStarted | MoveEnded | Answer | Faulted | ExperimentEnded
