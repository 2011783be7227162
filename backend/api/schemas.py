"""Request and response models at the API boundary. Strict: numbers must be JSON numbers, NaN
and infinity are refused, unknown fields are refused, and every unit is in the field's name.
The rules are in the schema where JSON Schema can say them (bounds, exactly one of two fields),
so a generated client or a fuzzer knows them; the soft limits, which the operator sets, are the
server's to check (422 naming the limit)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, model_validator
from pydantic.json_schema import SkipJsonSchema

from backend.records import Mode
from backend.runtime.commands import JOG_SPEED_UM_S, SETTING_LIMITS

STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
# Positions are bounded by the axis's sensor, which the console knows only once it runs: the
# app writes those bounds into the document (backend.api.app), and the service checks them
# (with the soft limits, naming both).
POSITIONS = {"MoveRequest": ("target_um",), "ConfigPatch": ("soft_min_um", "soft_max_um")}
DISTANCES = {"MoveRequest": ("by_um",), "JogStep": ("step_um",)}
FAULTS = Literal["sensor_dropout", "sensor_out_of_range", "amplifier_overload", "pzt_open_circuit"]


def _exactly_one_of(*names: str) -> dict[str, Any]:
    return {
        "oneOf": [
            {"required": [name], "not": {"required": [n for n in names if n != name]}}
            for name in names
        ]
    }


class MoveRequest(BaseModel):
    """Exactly one of target_um (absolute) and by_um (relative to the current target)."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        allow_inf_nan=False,
        json_schema_extra=_exactly_one_of("target_um", "by_um"),
    )
    # Either may be left out, neither may be null: the schema says number, not number-or-null.
    target_um: float | SkipJsonSchema[None] = Field(
        None, description="absolute target, um (within the soft limits: GET /config)"
    )
    by_um: float | SkipJsonSchema[None] = Field(
        None, description="relative move from the current target, um (the soft limits apply)"
    )

    @model_validator(mode="before")
    @classmethod
    def no_nulls(cls, data: Any) -> Any:
        """Left out, yes; null, no (the schema says number)."""
        if isinstance(data, dict):
            for name in ("target_um", "by_um"):
                if name in data and data[name] is None:
                    raise ValueError(f"{name} may be left out but not null")
        return data

    @model_validator(mode="after")
    def exactly_one(self) -> MoveRequest:
        if (self.target_um is None) == (self.by_um is None):
            raise ValueError("give exactly one of target_um and by_um")
        return self


AxisName = Annotated[str, StringConstraints(pattern=r"^[a-z][a-z0-9_]{0,15}$")]


class CoordinatedMoveRequest(BaseModel):
    model_config = STRICT
    targets_um: dict[AxisName, float] = Field(
        min_length=1,
        max_length=8,
        description="absolute target per axis, um (each within its axis's soft limits)",
        json_schema_extra={"additionalProperties": False},
    )


class MoveAccepted(BaseModel):
    move_id: str


class JogStep(BaseModel):
    model_config = STRICT
    step_um: float = Field(description="tweak step, um (a relative move; the soft limits apply)")


class JogVelocity(BaseModel):
    model_config = STRICT
    velocity_um_s: float = Field(
        ge=JOG_SPEED_UM_S.low,
        le=JOG_SPEED_UM_S.high,
        description="continuous jog velocity, um/s; renew within 0.5 s; 0 stops",
    )


def _setting(key: str) -> Any:
    limit = SETTING_LIMITS[key]
    return Field(None, ge=limit.low, le=limit.high, description=limit.unit)


class ConfigPatch(BaseModel):
    model_config = STRICT
    soft_min_um: float | None = Field(None, description="um, within the sensor's range")
    soft_max_um: float | None = Field(None, description="um, within the sensor's range")
    tolerance_nm: float | None = _setting("tolerance_nm")
    move_timeout_s: float | None = _setting("move_timeout_s")
    following_error_um: float | None = _setting("following_error_um")
    controller: Literal["hybrid", "paper", "pid"] | None = None
    retention_max_mb: float | None = Field(
        None,
        ge=0.0,
        le=1e7,
        description="MB of recorded telemetry kept, oldest runs dropped first; 0: no limit."
        " Console-wide",
    )
    retention_max_days: float | None = Field(
        None,
        ge=0.0,
        le=36_500.0,
        description="days a run's telemetry is kept; 0: no limit. Console-wide",
    )


class ModeView(BaseModel):
    mode: str
    code: int = Field(description="the mode's code in telemetry arrays")
    moving: bool = Field(description="the table is driven")
    latched: bool = Field(description="drives at zero until a reset")
    tracking: bool = Field(description="driven to a target of its own: its error is shown")


class LimitView(BaseModel):
    min: float
    max: float
    unit: str


class ConfigView(BaseModel):
    soft_min_um: float
    soft_max_um: float
    tolerance_nm: float
    move_timeout_s: float
    following_error_um: float
    controller: str
    sensor_min_um: float
    sensor_max_um: float
    retention_max_mb: float | None = Field(description="MB of telemetry kept (null: no limit)")
    retention_max_days: float | None = Field(description="days telemetry is kept (null: no limit)")
    limits: dict[str, LimitView] = Field(
        description="the range each setting may take (the soft limits: the sensor's range)"
    )
    jog_speed_um_s: LimitView = Field(description="the speeds a continuous jog may take")


class FaultRequest(BaseModel):
    model_config = STRICT
    fault: FAULTS


class Status(BaseModel):
    status: str


class Health(Status):
    data_dir: str | None = Field(
        None, description="where runs and the audit log are kept (to callers who may read)"
    )
    telemetry_mb: float | None = Field(
        None, description="MB of recorded telemetry on disk (to callers who may read)"
    )


class LeaseView(BaseModel):
    holder: str | None = Field(description="the holder's display name (X-Client-Id), or null")
    since_s: float | None = Field(description="s since the lease was taken")
    since_wall: float | None = Field(description="when it was taken, Unix time, s")
    yours: bool = Field(description="the request carried the holder's lease token")


class LeaseGranted(LeaseView):
    lease_token: str = Field(description="send it as X-Lease-Token with every command")


class MoveView(BaseModel):
    move_id: str
    axis: str
    status: str
    target_um: float
    start_um: float | None
    client: str
    reason: str | None
    command_latency_ms: float | None
    metrics: dict[str, Any] | None


class CoordinatedMoveView(BaseModel):
    move_id: str
    status: str = Field(description="queued, moving, settled (every axis), failed, stopped")
    client: str
    targets_um: dict[str, float]
    start_spread_ms: float | None = Field(
        description="between the first tick of the first axis and of the last, ms"
    )
    all_settled_s: float | None = Field(
        description="from the common start until the last axis settled, s"
    )
    reason: str | None
    axes: dict[str, MoveView]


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


class AxisInfo(BaseModel):
    name: str
    stage: str = Field(description='"sim", or the board\'s URL')
    model: str = Field(
        description='what its controller is built on: "nominal", or the commissioned profile'
    )
    config: ConfigView
    state: State


class RunInfo(BaseModel):
    model_config = ConfigDict(extra="allow")
    run_id: str
    status: Literal["recording", "complete", "interrupted"]
    bytes: int = Field(description="size of its telemetry on disk, bytes (0 once dropped)")
    dropped_wall: float | None = Field(
        None, description="when retention removed its telemetry, s since the epoch"
    )
    samples: int = Field(description="1 kHz samples written")


class AuditEntry(BaseModel):
    model_config = ConfigDict(extra="allow")  # the command's details: axis, target_um, ...
    time: float = Field(description="when, s since the epoch")
    client: str = Field(description="who: the client's name (X-Client-Id), or server")
    command: str
    result: str = Field(description="accepted, ok, or refused: and why")


class PastMove(BaseModel):
    move_id: str
    axis: str
    received_wall: float = Field(description="when the console accepted it, s since the epoch")
    status: str = Field(description="settled, stopped, failed or superseded")
    target_um: float
    start_um: float | None
    client: str | None
    reason: str | None
    settle_s: float | None
    final_error_nm: float | None
    metrics: dict[str, Any] | None
    run_id: str | None = Field(
        None, description="the run that recorded it (its telemetry: /runs/{run_id}/...)"
    )


class Scene(BaseModel):
    viser_port: int | None


class TelemetryClients(BaseModel):
    messages_published: int
    clients: list[dict[str, Any]]


class MeasuredValue(BaseModel):
    value: float
    uncertainty: float = Field(description="one standard error (or the spread), in `unit`")
    unit: str
    source: Literal["measured", "nominal"] = Field(
        description="nominal: not measured within the experiments' budget; the nominal value"
        " stays in force (`reason` says why)"
    )
    reason: str | None = None


class CommissionStep(BaseModel):
    step: str = Field(description="rest, coil, sliding, breakaway, pulses forward, ...")
    values: dict[str, MeasuredValue]


class CommissionPlot(BaseModel):
    experiment: str = Field(description="centring, rest, breakaway, coil, pulses")
    x: list[float]
    x_unit: str = Field(description='"s" (time from its start) or "V" (pulse amplitude)')
    y: list[float]
    y_unit: str = Field(description='"um" (the reading) or "nm" (each pulse\'s step)')
    y2: list[float] = Field(description="the coil current against the same x (or none)")
    y2_unit: str


class Commission(BaseModel):
    """An axis's last commissioning: its progress while it runs, then its result."""

    axis: str
    state: Literal["none", "running", "done", "failed", "stopped"]
    step: str | None = Field(None, description="the experiment under way (or last)")
    message: str | None = Field(None, description="the result, or why it stopped or failed")
    client: str | None = None
    started: float | None = Field(None, description="when it started (Unix time, s)")
    finished: float | None = Field(None, description="when it ended (Unix time, s)")
    steps: list[CommissionStep] = Field(default_factory=list, description="each fit as it came")
    plot: CommissionPlot | None = Field(None, description="the last experiment's readings")
    profile: str | None = Field(None, description="the profile written (TOML)")
    model: str | None = Field(
        None,
        description='done: "commissioned" (in use) or "nominal" (the model before kept); '
        "none: what the axis's controller is built on",
    )
    validation: dict[str, float | int | bool] = Field(default_factory=dict)
