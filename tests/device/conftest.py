"""The stage emulator as a real subprocess (`piezo-console emulator`), and a console's control
loop on a DeviceStage connected to it over loopback TCP or the emulator's pty (serial)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from backend.hardware.device import DeviceStage, transport_for
from backend.runtime.loop import ControlLoop, LoopConfig
from backend.runtime.telemetry import MODE_INDEX
from tests.api.conftest import start_server  # noqa: F401 - the console server fixture

REPO = Path(__file__).resolve().parents[2]
READY = re.compile(r"ready on tcp://127\.0\.0\.1:(\d+)(?: serial://(\S+))? \((\w+)\)")


class Emulator:
    """One `piezo-console emulator` process; `tcp_url` and, with --serial, `serial_url`."""

    def __init__(self, *args: str, port: int = 0) -> None:
        cmd = [sys.executable, "-m", "backend.cli", "emulator", "--port", str(port), *args]
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        match = READY.search(line)
        if match is None:
            self.proc.kill()
            _, err = self.proc.communicate()
            raise AssertionError(f"emulator did not start: {line!r} {err!r}")
        self.port = int(match.group(1))
        self.tcp_url = f"tcp://127.0.0.1:{self.port}"
        self.serial_url = f"serial://{match.group(2)}" if match.group(2) else None

    def url(self, link: str) -> str:
        url = self.tcp_url if link == "tcp" else self.serial_url
        assert url is not None
        return url

    def stop(self, sig: int = signal.SIGTERM) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            out, _ = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        return out


@pytest.fixture
def start_emulator() -> Iterator[Callable[..., Emulator]]:
    started: list[Emulator] = []

    def start(*args: str, port: int = 0) -> Emulator:
        emulator = Emulator(*args, port=port)
        started.append(emulator)
        return emulator

    yield start
    for emulator in started:
        emulator.stop()


@pytest.fixture(params=["tcp", "serial"])
def link(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"not {what} within {timeout_s} s")
        time.sleep(0.005)


class Console:
    """A control loop on a DeviceStage, as the server runs it, without the HTTP layer."""

    def __init__(self, url: str, **config: float) -> None:
        self.stage = DeviceStage(transport_for(url))
        self.loop = ControlLoop(self.stage, LoopConfig(-5e-6, 485e-6, **config))
        self.loop.start()

    @property
    def mode(self) -> str:
        return self.loop.snapshot.mode

    def close(self) -> None:
        self.loop.stop()
        self.stage.close()

    def first_fault_tick(self, since_seq: int) -> tuple[int, dict[str, float]]:
        """(index, the next sample) of the first fault sample after since_seq."""
        _, cols = self.loop.ring.read(since_seq)
        faulted = (cols["mode"] == MODE_INDEX["fault"]).nonzero()[0]
        assert faulted.size, "no fault sample"
        i = int(faulted[0])
        assert i + 1 < len(cols["mode"]), "no sample after the fault yet"
        return i, {k: float(v[i + 1]) for k, v in cols.items()}


@pytest.fixture
def console() -> Iterator[Callable[..., Console]]:
    made: list[Console] = []

    def make(url: str, **config: float) -> Console:
        c = Console(url, **config)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()
