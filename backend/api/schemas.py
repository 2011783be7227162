"""Request and response models at the API boundary. Strict: numbers must be JSON numbers, NaN
and infinity are refused, unknown fields are refused, and every unit is in the field's name."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from backend.records import Mode

STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
Finite = float


class MoveRequest(BaseModel):
    model_config = STRICT
    target_um: Finite | None = Field(None, description="absolute target, um")
    by_um: Finite | None = Field(None, description="relative move from the current target, um")

    @model_validator(mode="after")
    def exactly_one(self) -> MoveRequest:
        if (self.target_um is None) == (self.by_um is None):
            raise ValueError("give exactly one of target_um and by_um")
        return self


class MoveAccepted(BaseModel):
    move_id: str


class JogStep(BaseModel):
    model_config = STRICT
    step_um: Finite = Field(description="tweak step, um (relative move)")


class JogVelocity(BaseModel):
    model_config = STRICT
    velocity_um_s: Finite = Field(description="continuous jog velocity, um/s; renew within 0.5 s")


class ConfigPatch(BaseModel):
    model_config = STRICT
    soft_min_um: Finite | None = None
    soft_max_um: Finite | None = None
    tolerance_nm: Finite | None = Field(None, ge=1.0, le=10_000.0)
    move_timeout_s: Finite | None = Field(None, ge=0.5, le=120.0)
    following_error_um: Finite | None = Field(None, ge=1.0, le=500.0)
    controller: Literal["hybrid", "paper", "pid"] | None = None


class FaultRequest(BaseModel):
    model_config = STRICT
    fault: Literal[
        "sensor_dropout", "sensor_out_of_range", "amplifier_overload", "pzt_open_circuit"
    ]


class State(BaseModel):
    """An axis's latest sample. Every number is null when it is not known (no reading, no
    target, a lost link), never a stale value."""

    mode: Mode
    position_um: float | None
    target_um: float | None
    error_nm: float | None
    in_position: bool
    vcm_voltage_v: float | None
    pzt_voltage_v: float | None
    coil_current_a: float | None
    fault: str | None
    time_s: float | None
    pulses: int
    seq: int
    lag_ms: float | None
    overruns: int
