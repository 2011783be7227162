"""The control lease: one client commands at a time, and proves it with a token the server gave.

A client's name (the X-Client-Id it sends) is for people: the audit log and the page say who
holds control. The proof is the lease token, random and issued by the server when the lease is
taken (explicitly, or by the first command while nobody holds it); every command carries it.
Anyone may watch, stop and e-stop; a command without the holder's token is refused naming the
holder and since when, until the holder releases, the lease is taken over (audited), or it has
been idle for LEASE_IDLE_S.
"""

from __future__ import annotations

import hmac
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

LEASE_IDLE_S = 300.0


class Refused(RuntimeError):  # noqa: N818 - an HTTP 409, named as users see it
    """A command refused by state (fault, e-stop, another client holds control)."""


class Audit(Protocol):
    def record(self, client: str, command: str, result: str, **details: Any) -> None: ...


@dataclass(slots=True)
class Caller:
    """Who is asking: a display name, the lease token the request carried (if any), and what to
    do with a token the server grants during the request (the API puts it in a header)."""

    name: str
    lease_token: str | None = None
    on_grant: Callable[[str], None] = field(default=lambda _token: None)

    def grant(self, token: str) -> None:
        self.lease_token = token
        self.on_grant(token)


class ControlLease:
    """`clock`: the time idleness is measured on (monotonic: a wall clock set back would keep
    an idle lease); `wall`: the time "since" is shown in. Both passed in, so a test runs them."""

    def __init__(
        self,
        audit: Audit,
        idle_s: float = LEASE_IDLE_S,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self._audit = audit
        self._idle_s = idle_s
        self._clock, self._wall = clock, wall
        self._lock = threading.Lock()  # held for a few comparisons, never across I/O
        self.holder: str | None = None
        self._token: str | None = None
        self.since_wall = 0.0
        self._since = 0.0
        self._last_used = 0.0

    def _expire(self, now: float) -> None:
        if self.holder is not None and now - self._last_used > self._idle_s:
            self._audit.record(self.holder, "lease expired", "released")
            self.holder = self._token = None

    def _holds(self, caller: Caller) -> bool:
        return (
            self._token is not None
            and caller.lease_token is not None
            and hmac.compare_digest(caller.lease_token.encode(), self._token.encode())
        )

    def _refusal(self) -> Refused:
        since = time.strftime("%H:%M:%S", time.localtime(self.since_wall))
        return Refused(
            f"another console has control: {self.holder!r} since {since}; take it over "
            "(the page's Take over, or POST /api/v1/lease/takeover)"
        )

    def _give(self, caller: Caller, now: float) -> str:
        token = secrets.token_urlsafe(18)
        self.holder, self._token = caller.name, token
        self._since = self._last_used = now
        self.since_wall = self._wall()
        return token

    def check(self, caller: Caller, command: str) -> None:
        """The caller may command: it holds the lease, or takes it now (nobody holds it). A
        refusal is audited with the command it refused."""
        now = self._clock()
        granted = None
        refusal = None
        with self._lock:
            self._expire(now)
            if self.holder is None:
                granted = self._give(caller, now)
            elif self._holds(caller):
                self._last_used = now
            else:
                refusal, holder = self._refusal(), self.holder
        if refusal is not None:
            self._audit.record(caller.name, command, f"refused: control held by {holder}")
            raise refusal
        if granted is not None:
            self._audit.record(caller.name, "lease acquire", "ok", implicit=True)
            caller.grant(granted)

    def acquire(self, caller: Caller, takeover: bool = False) -> dict[str, Any]:
        now = self._clock()
        with self._lock:
            self._expire(now)
            previous = self.holder
            if self.holder is not None and not self._holds(caller) and not takeover:
                refusal = self._refusal()
            else:
                refusal = None
                token = self._give(caller, now)
        if refusal is not None:
            self._audit.record(caller.name, "lease acquire", f"refused: held by {previous}")
            raise refusal
        self._audit.record(
            caller.name, "lease takeover" if takeover else "lease acquire", "ok", previous=previous
        )
        caller.grant(token)
        return {**self.info(caller), "lease_token": token}

    def release(self, caller: Caller) -> dict[str, Any]:
        with self._lock:
            if self.holder is not None and not self._holds(caller):
                refusal: Refused | None = Refused(
                    f"control is held by {self.holder!r}: only its holder can release it"
                )
            else:
                refusal = None
                self.holder = self._token = None
        if refusal is not None:
            self._audit.record(caller.name, "lease release", "refused: not the holder")
            raise refusal
        self._audit.record(caller.name, "lease release", "ok")
        return self.info(caller)

    def info(self, caller: Caller | None = None) -> dict[str, Any]:
        """Who holds control and since when; `yours`: the caller carries the holder's token."""
        now = self._clock()
        with self._lock:
            self._expire(now)
            holder, since, since_wall = self.holder, self._since, self.since_wall
            yours = caller is not None and self._holds(caller)
        return {
            "holder": holder,
            "since_s": (now - since) if holder else None,
            "since_wall": since_wall if holder else None,
            "yours": yours,
        }
