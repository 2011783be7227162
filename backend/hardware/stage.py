"""The stage interface the control loop drives: a simulated stage or a real controller board.

It is what the hardware gives and takes: the quantized position, the measured coil current, the
amplifier outputs, the stage's own time and fault bits coming in; VCM voltages and PZT pulses
going out. A controller never sees more.

One exchange per tick. The loop `collect()`s the readings that arrived (one per stage tick; more
than one when the host was late and a board on its own clock kept going), ticks on each, and
`send()`s a `DrivePlan`: the command for the next tick and, for a board with a horizon, the
commands predicted for the ticks after it, which the board plays out if the next exchange is
late. `advance()` then lets one tick pass (a simulation, a lockstep board) or makes the exchange
(a board on its own clock).
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

TICK_S = 1e-3  # the stage's sample and command period: the boards' clock, the loops' tick
MAX_HORIZON_TICKS = 200  # the longest plan a board accepts
KEEPALIVE_S = 0.01


class StageFault(enum.IntFlag):
    """Fault bits, in the manner of commercial piezo controllers."""

    NONE = 0
    SENSOR_OUT_OF_RANGE = 1
    SENSOR_MISSING = 2
    AMPLIFIER_OVERLOAD = 4
    OVER_TEMPERATURE = 8
    CURRENT_LIMIT = 16
    PZT_DRIVER = 32
    COMMUNICATION = 64  # the link is lost, or the board's heartbeat watchdog tripped
    SIMULATOR = 128  # the simulated stage could not compute the next tick
    HORIZON = 256  # the board played its last planned command and the next did not come

    def describe(self) -> str:
        names = [_FAULT_TEXT.get(f, (f.name or "").lower()) for f in StageFault if f and f in self]
        return ", ".join(names) if names else "none"


_FAULT_TEXT = {
    StageFault.SENSOR_OUT_OF_RANGE: "sensor out of range",
    StageFault.SENSOR_MISSING: "sensor missing",
    StageFault.AMPLIFIER_OVERLOAD: "amplifier overload",
    StageFault.OVER_TEMPERATURE: "over temperature",
    StageFault.CURRENT_LIMIT: "current limit",
    StageFault.PZT_DRIVER: "pzt driver",
    StageFault.COMMUNICATION: "communication",
    StageFault.SIMULATOR: "simulator",
    StageFault.HORIZON: "command horizon ran out",
}
# Faults a reset cannot clear while they are reported: their cause must go first.
PERSISTENT = (
    StageFault.SENSOR_MISSING
    | StageFault.AMPLIFIER_OVERLOAD
    | StageFault.OVER_TEMPERATURE
    | StageFault.CURRENT_LIMIT
    | StageFault.PZT_DRIVER
)


@dataclass(slots=True)
class StageReading:
    """One sample of the stage, at `time_s` of its own clock. Mutable: stages fill the same
    objects in place, tick after tick."""

    time_s: float = 0.0
    position_m: float = float("nan")  # quantized; NaN when the sensor (or the link) is missing
    coil_current_a: float = 0.0
    vcm_voltage_v: float = 0.0  # the amplifier outputs at this instant
    pzt_voltage_v: float = 0.0
    faults: int = 0  # StageFault bits
    true_position_m: float = float("nan")  # a simulation's truth, for plots; NaN on a device
    # The plan index a board on its own clock played for the tick before this reading: how
    # many ticks old the prediction it used was (0: the command sent for that tick).
    plan_depth: int = 0


class DrivePlan:
    """Drive commands from the next tick on: `vcm_v[0]` for the next tick, `vcm_v[1:count]` the
    controller's prediction for the ticks after it, and at most one PZT pulse, fired at the
    start of the next tick. `pulse_id` numbers pulses so a board fires each at most once."""

    __slots__ = ("count", "pulse_amplitude_v", "pulse_id", "pulse_width_s", "vcm_v")

    def __init__(self, capacity: int = MAX_HORIZON_TICKS) -> None:
        self.vcm_v = np.zeros(capacity)
        self.count = 1
        self.pulse_amplitude_v = 0.0
        self.pulse_width_s = 0.0
        self.pulse_id = 0

    def zero(self, count: int = 1) -> None:
        """Both drives at zero for `count` ticks (a board's whole horizon: rest is planned)."""
        self.vcm_v[:count] = 0.0
        self.count = count
        self.pulse_amplitude_v = 0.0


class Stage(ABC):
    """A stage under control. All times are the stage's own, in seconds."""

    name: str = "stage"
    tick_s: float = TICK_S

    def __init__(self, batch: int = 1) -> None:
        self.readings = [StageReading() for _ in range(batch)]
        self.pulses_dropped = 0  # pulses the board did not fire (the plan came too late)
        # Called at least every KEEPALIVE_S while the stage waits (for a board's reply): the
        # loop's heartbeat, so a watchdog can tell a loop that waits from one that hangs.
        self.keepalive: Callable[[], None] | None = None

    @property
    @abstractmethod
    def realtime(self) -> bool:
        """True if the stage runs on its own clock (a board); False if advance() moves its time
        (a simulation or a lockstep board, kept in step with the wall clock by the loop)."""

    @property
    def horizon_ticks(self) -> int:
        """How many commands a plan may carry (1: the stage needs no prediction)."""
        return 1

    @property
    @abstractmethod
    def time_s(self) -> float: ...

    def refresh(self) -> None:  # noqa: B027 - a board on its own clock overrides it
        """Fetch the readings taken since the last exchange (a board on its own clock)."""

    @abstractmethod
    def collect(self) -> int:
        """The number of new readings since the last call, in readings[0..n-1], oldest first."""

    @abstractmethod
    def send(self, plan: DrivePlan) -> None:
        """The commands from the next tick on (the stage keeps what it needs: not the plan)."""

    @abstractmethod
    def advance(self) -> None:
        """One tick of stage time (lockstep), or the next exchange with a board on its clock."""

    @abstractmethod
    def zero_drives(self) -> None:
        """Both drives to zero now, a running PZT pulse ended: the safe state."""

    def fault_detail(self) -> str | None:
        """More about the faults the readings report, where the stage knows (a lost link's
        cause, a board's horizon, a stalled simulator)."""
        return None

    def reset_faults(self) -> None:  # noqa: B027 - optional hook
        """The operator's reset: acknowledge latched faults (a device's lost link)."""

    def inject(self, fault: str) -> None:
        """Make the stage report a fault (a simulator, an emulated board: tests and demos)."""
        raise NotImplementedError(f"{self.name} has no fault injection")

    def clear_faults(self) -> None:
        """End every injected fault."""
        raise NotImplementedError(f"{self.name} has no fault injection")

    @property
    def can_inject(self) -> bool:
        return False

    def link_stats(self) -> dict[str, Any] | None:
        """Counters of the link to a board (None for a simulation)."""
        return None

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the device."""
