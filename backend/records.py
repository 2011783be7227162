"""The records the console's parts exchange: the mode of an axis, a move's status and the
telemetry sample.

Defined once here and derived everywhere else: the control loop writes samples with these
columns, the recorder stores them, the WebSocket hub sends them, the API documents them, and
the Python client, the IOC and the 3D scene take the move statuses and modes from here. This
module imports nothing (the client may use it without the server).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Mode(enum.StrEnum):
    """What an axis is doing. A controller is in one of the first four; the rest are the
    supervisor's. A mode is its own JSON spelling (`Mode.HOLDING == "holding"`); in telemetry
    arrays it is stored as its `code`, the position in this list."""

    IDLE = "idle"
    ROUGH = "rough"  # the VCM's long move (IVSC)
    PRECISION = "precision"  # PZT impacts and thrust trims (IFC) for the last micrometres
    HOLDING = "holding"  # in position, held
    JOGGING = "jogging"
    STOPPING = "stopping"
    FAULT = "fault"
    ESTOP = "estop"
    COMMISSIONING = "commissioning"  # an experiment of commissioning drives the stage

    @property
    def code(self) -> int:
        return _CODES[self]

    @classmethod
    def from_code(cls, code: int) -> Mode:
        return _MODES[code]

    @property
    def moving(self) -> bool:
        return self in (
            Mode.ROUGH,
            Mode.PRECISION,
            Mode.JOGGING,
            Mode.STOPPING,
            Mode.COMMISSIONING,
        )

    @property
    def latched(self) -> bool:
        """Fault or e-stop: drives at zero until a reset."""
        return self in (Mode.FAULT, Mode.ESTOP)

    @property
    def tracking(self) -> bool:
        """Driven to a target of its own, so that target less position is an error to show."""
        return self in (Mode.ROUGH, Mode.PRECISION, Mode.HOLDING)


class MoveStatus(enum.StrEnum):
    """How a move stands, as the API, the store and the client spell it. Queued and moving are
    under way; the rest are how it ended, and only settled is success."""

    QUEUED = "queued"  # accepted, not yet started (a coordinated move before its tick)
    MOVING = "moving"
    SETTLED = "settled"
    FAILED = "failed"  # a fault or an e-stop ended it
    STOPPED = "stopped"
    SUPERSEDED = "superseded"  # a newer move or a jog took the axis

    @property
    def running(self) -> bool:
        return self in (MoveStatus.QUEUED, MoveStatus.MOVING)


_MODES = tuple(Mode)
_CODES = {m: i for i, m in enumerate(_MODES)}
MODE_LABELS = tuple(m.value for m in Mode)


@dataclass(frozen=True, slots=True)
class Column:
    """One column of the 1 kHz telemetry: its name (with the unit in it), the unit, and the
    decimals it is written with (CSV, JSON); `live` columns are sent on the WebSocket."""

    name: str
    unit: str
    decimals: int
    live: bool = True
    description: str = ""


# The telemetry sample, in order. `seq` (the sample's number) comes first in every form.
TELEMETRY: tuple[Column, ...] = (
    Column("t_s", "s", 6, description="stage time of the sample"),
    Column("target_um", "um", 5, description="where the controller is taking the table"),
    Column("position_um", "um", 5, description="the sensor's reading"),
    Column("true_position_um", "um", 6, live=False, description="simulator only: the truth"),
    Column("vcm_voltage_v", "V", 5, description="VCM amplifier output"),
    Column("pzt_voltage_v", "V", 3, description="PZT amplifier output"),
    Column("coil_current_a", "A", 4, description="the current monitor's reading"),
    Column("mode", "", 0, description="the axis's mode"),
    Column("u_eq_v", "V", 5, description="IVSC equivalent control (rough moves)"),
    Column("delta_u_v", "V", 5, description="IVSC supervisor term (rough moves)"),
)
TELEMETRY_NAMES = tuple(c.name for c in TELEMETRY)
NUMERIC_COLUMNS = tuple(c.name for c in TELEMETRY if c.name != "mode")
LIVE_COLUMNS = tuple(c.name for c in TELEMETRY if c.live)
