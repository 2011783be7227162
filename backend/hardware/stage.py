"""The stage interface the control loop drives: a simulated stage or a real controller board.

It is what the hardware gives and takes: the quantized position, the measured coil current, the
VCM voltage, PZT pulses, the stage's own time, and fault bits. A controller never sees more.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from typing import NamedTuple


class StageFault(enum.IntFlag):
    """Fault bits, in the manner of commercial piezo controllers."""

    NONE = 0
    SENSOR_OUT_OF_RANGE = 1
    SENSOR_MISSING = 2
    AMPLIFIER_OVERLOAD = 4
    OVER_TEMPERATURE = 8
    CURRENT_LIMIT = 16
    PZT_DRIVER = 32
    COMMUNICATION = 64

    def describe(self) -> str:
        names = [(f.name or "").lower().replace("_", " ") for f in StageFault if f and f in self]
        return ", ".join(names) if names else "none"


class StageReading(NamedTuple):
    time_s: float
    position_m: float
    coil_current_a: float
    faults: StageFault


class Stage(ABC):
    """A stage under control. All times are the stage's own, in seconds."""

    name: str = "stage"

    @property
    @abstractmethod
    def time_s(self) -> float: ...

    @property
    @abstractmethod
    def realtime(self) -> bool:
        """True if the stage runs on its own clock (a device); False if the caller's advance()
        moves its time (a simulation, kept in step with the wall clock by the loop)."""

    @abstractmethod
    def read(self) -> StageReading: ...

    @abstractmethod
    def set_vcm_voltage(self, volts: float) -> float: ...

    @abstractmethod
    def fire_pzt_pulse(self, amplitude_v: float, width_s: float) -> float: ...

    @abstractmethod
    def advance(self, duration_s: float) -> None:
        """Let duration_s of stage time pass with the commands as they are."""

    @property
    @abstractmethod
    def pulse_active(self) -> bool: ...

    @property
    @abstractmethod
    def vcm_voltage_v(self) -> float: ...

    @property
    @abstractmethod
    def pzt_voltage_v(self) -> float: ...

    def true_position_m(self) -> float | None:
        """The true table position where it is known (a simulation); None on a real device."""
        return None

    def fault_detail(self) -> str | None:
        """More about the faults read() reports, where the stage knows (a lost link's cause)."""
        return None

    def reset_faults(self) -> None:  # noqa: B027 - optional hook
        """The operator's reset: acknowledge latched faults (a device's lost link)."""

    def zero_drives(self) -> None:
        """Both drives to zero: the safe state."""
        self.set_vcm_voltage(0.0)

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the device."""
