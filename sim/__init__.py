"""The physics of the piezo-VCM stage of Liu & Wang: plant, electronics, simulated device.

The parameters and the errors load at once; the compiled physics (numba, its cache) only when
a simulator or the derivatives are first asked for, so that a process which only reads a plant
file (the console's server) does not pay for it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sim.errors import PulseBusyError, SimulatorStalled
from sim.params import ParameterError, StageParams

if TYPE_CHECKING:
    from sim.physics import derivatives
    from sim.stage import Reading, SimStage

_LAZY = {"derivatives": "sim.physics", "Reading": "sim.stage", "SimStage": "sim.stage"}

__all__ = [
    "ParameterError",
    "PulseBusyError",
    "Reading",
    "SimStage",
    "SimulatorStalled",
    "StageParams",
    "derivatives",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
