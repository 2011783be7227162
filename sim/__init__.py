"""The physics of the piezo-VCM stage of Liu & Wang: plant, electronics, simulated device."""

from sim.params import ParameterError, StageParams
from sim.physics import derivatives
from sim.stage import PulseBusyError, Reading, SimStage, SimulatorStalled

__all__ = [
    "ParameterError",
    "PulseBusyError",
    "Reading",
    "SimStage",
    "SimulatorStalled",
    "StageParams",
    "derivatives",
]
