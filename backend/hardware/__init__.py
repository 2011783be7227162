"""One stage interface for the simulated stage and real devices, and its implementations."""

from backend.hardware.stage import Stage, StageFault, StageReading

__all__ = ["Stage", "StageFault", "StageReading"]
