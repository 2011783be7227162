"""Commands the API hands to the control loop. Validated before they are queued: the loop only
acts on them."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Move:
    move_id: str
    target_m: float
    client: str
    relative: bool = False


@dataclass(frozen=True, slots=True)
class JogVelocity:
    velocity_m_s: float
    client: str


@dataclass(frozen=True, slots=True)
class JogStop:
    client: str


@dataclass(frozen=True, slots=True)
class Stop:
    client: str


@dataclass(frozen=True, slots=True)
class Estop:
    client: str


@dataclass(frozen=True, slots=True)
class Reset:
    client: str


@dataclass(frozen=True, slots=True)
class InjectFault:
    fault: str
    client: str


@dataclass(frozen=True, slots=True)
class SetController:
    name: str
    client: str


Command = Move | JogVelocity | JogStop | Stop | Estop | Reset | InjectFault | SetController
