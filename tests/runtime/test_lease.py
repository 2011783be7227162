"""The control lease on its own, on a clock the test runs: who may command, idle expiry, the
refusal's text, takeover, and that every change is audited."""

from __future__ import annotations

from typing import Any

import pytest

from backend.runtime.lease import LEASE_IDLE_S, Caller, ControlLease, Refused


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class Audit:
    def __init__(self) -> None:
        self.entries: list[tuple[str, str, str]] = []

    def record(self, client: str, command: str, result: str, **_details: Any) -> None:
        self.entries.append((client, command, result))


def test_the_first_command_takes_the_lease_and_another_client_is_refused_until_it_idles() -> None:
    clock, audit = Clock(), Audit()
    lease = ControlLease(audit, clock=clock, wall=lambda: 1_700_000_000.0)
    alice, bob = Caller("alice"), Caller("bob")
    lease.check(alice, "move")  # nobody held it: granted
    assert alice.lease_token and lease.holder == "alice"
    with pytest.raises(Refused, match="another console has control: 'alice' since"):
        lease.check(bob, "move")
    assert ("bob", "move", "refused: control held by alice") in audit.entries
    clock.now += LEASE_IDLE_S - 1.0
    lease.check(alice, "jog")  # used again: idle from now
    clock.now += LEASE_IDLE_S - 1.0
    with pytest.raises(Refused):
        lease.check(bob, "move")
    clock.now += 2.0  # idle past LEASE_IDLE_S
    lease.check(bob, "move")
    assert lease.holder == "bob" and ("alice", "lease expired", "released") in audit.entries
    info = lease.info(bob)
    assert info["yours"] and info["since_s"] == 0.0 and info["since_wall"] == 1_700_000_000.0


def test_a_takeover_moves_the_lease_and_only_the_holder_releases_it() -> None:
    clock = Clock()
    lease = ControlLease(Audit(), clock=clock)
    alice, bob = Caller("alice"), Caller("bob")
    lease.acquire(alice)
    with pytest.raises(Refused):
        lease.acquire(bob)
    clock.now += 5.0
    assert lease.info(alice)["since_s"] == 5.0
    taken = lease.acquire(bob, takeover=True)
    assert taken["holder"] == "bob" and taken["lease_token"] == bob.lease_token
    assert not lease.info(alice)["yours"]  # the old token proves nothing now
    with pytest.raises(Refused, match="only its holder can release it"):
        lease.release(alice)
    assert lease.release(bob)["holder"] is None
