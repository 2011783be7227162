"""What can be asked of the index: runs, moves and audit entries, by axis, time, outcome,
target and settle time, a page at a time."""

from __future__ import annotations

from dataclasses import dataclass

# The most rows one query returns: a page of 1,000 moves is read in about 25 ms on a 2-core VM,
# one of 10,000 took 230 ms (decoding rows into Python, not finding them); ask for more pages.
MAX_PAGE = 1000


@dataclass(frozen=True, slots=True)
class RunQuery:
    axis: str | None = None
    status: str | None = None
    since_wall: float | None = None  # started at or after, s since the epoch
    until_wall: float | None = None  # started before
    # Runs with a move that matches all of these (None: not asked for).
    outcome: str | None = None  # the move's status: settled, stopped, failed, superseded
    target_min_um: float | None = None
    target_max_um: float | None = None
    settle_min_s: float | None = None
    settle_max_s: float | None = None
    limit: int = 1000
    offset: int = 0
    newest_first: bool = False


@dataclass(frozen=True, slots=True)
class MoveQuery:
    axis: str | None = None
    status: str | None = None  # the outcome: settled, stopped, failed, superseded
    since_wall: float | None = None  # received at or after
    until_wall: float | None = None
    target_min_um: float | None = None
    target_max_um: float | None = None
    settle_min_s: float | None = None  # settle_s at or above
    settle_max_s: float | None = None  # settle_s at or below
    limit: int = 100
    offset: int = 0
    newest_first: bool = False


@dataclass(frozen=True, slots=True)
class AuditQuery:
    client: str | None = None
    command: str | None = None
    since_wall: float | None = None
    until_wall: float | None = None
    limit: int = 100
    offset: int = 0
    newest_first: bool = False
