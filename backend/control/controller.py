"""The one interface every controller has, and the factory that builds one by name.

A controller is pure: one `tick(position_m, current_a)` per sample with what the hardware gives,
its commands left in attributes; targets, jogs and stops come in as calls; `predict` tells the
drive it expects to give on the next ticks (a board on its own clock plays those if the next
exchange is late). The tick period and the model of the stage are passed in, never assumed.
"""

from __future__ import annotations

from typing import Any, Protocol

from backend.control.model import NominalModel
from backend.control.pid import PidController
from backend.control.switching import SwitchingController
from backend.control.tunings import CONTROLLER_NAMES, SWITCHING_TUNINGS
from backend.records import Mode


class Controller(Protocol):
    mode: Mode
    target_m: float
    vcm_voltage_v: float
    pulse_amplitude_v: float  # > 0: fire a pulse of this amplitude this tick
    pulse_width_s: float

    @property
    def name(self) -> str: ...
    @property
    def pulses(self) -> int: ...
    @property
    def u_eq_v(self) -> float: ...
    @property
    def delta_u_v(self) -> float: ...
    @property
    def stalled(self) -> bool:
        """A breakaway that has not come at twice the thrust expected: the table is stuck."""

    @property
    def breakaway_force_n(self) -> float: ...
    @property
    def reference_m(self) -> float:
        """Where the reference is now (a rough move's trajectory; the target otherwise)."""

    @property
    def velocity_m_per_s(self) -> float: ...

    def reset(self, position_m: float) -> None: ...
    def set_target(
        self, target_m: float, position_m: float, current_a: float, halt: bool = False
    ) -> None:
        """A new target; halt=True for a stop to its halt_point (brake, never break away)."""

    def jog(self, velocity_m_s: float, position_m: float, current_a: float) -> None: ...
    def tick(self, position_m: float, current_a: float) -> None: ...
    def predict(self, out: Any, count: int) -> None: ...
    def cancel_pulse(self) -> None: ...
    def resync(self, current_a: float) -> None: ...
    def replan(self, position_m: float, current_a: float) -> None: ...
    def halt_point(self, position_m: float) -> float: ...
    def stop_point(self, max_decel_m_s2: float = 0.5) -> float: ...
    def learned(self) -> dict[str, float]:
        """What it has learned about this stage online (friction, PZT step gains), by name."""

    def adopt(self, learned: dict[str, float]) -> None:
        """Start from what an earlier controller of this stage learned (names it does not use
        are ignored)."""


def make_controller(name: str, model: NominalModel, dt_s: float) -> Controller:
    """A fresh controller by name: hybrid, paper (the switching controller's two tunings) or
    pid (the VCM-only baseline)."""
    if name == "pid":
        return PidController(model, dt_s=dt_s)
    if name in SWITCHING_TUNINGS:
        return SwitchingController(SWITCHING_TUNINGS[name], model, dt_s)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}")
