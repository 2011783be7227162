"""The console and the emulator as a user starts them, for the benchmarks and the tests: each a
real process (`python -m backend.cli ...`), its output kept line by line as it comes.

`Console` starts `serve --port 0` and reads the port from the address line the server prints
once it listens; `stop()` sends SIGTERM and waits, and kills only a process that hangs.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any, TypeVar

REPO = Path(__file__).resolve().parents[2]
ADDRESS = re.compile(r"^piezo-console: console at http://127\.0\.0\.1:(\d+)/")
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 15.0


class ProcessExited(AssertionError):  # noqa: N818 - what a test or a bench sees
    """The process ended before it printed what was waited for (e.g. its port was taken)."""


class Process:
    """A child process; its stdout and stderr lines are kept, and stdout's can be waited for."""

    def __init__(
        self, args: list[str], env: dict[str, str] | None = None, cwd: Path = REPO
    ) -> None:
        env = dict(os.environ if env is None else env)
        env.pop("PIEZO_CONSOLE_TOKEN", None)  # a token only when the args give one
        env["PYTHONUNBUFFERED"] = "1"
        self.args = args
        self.proc = subprocess.Popen(
            args,
            cwd=cwd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self._readers = [
            threading.Thread(target=self._drain, args=(self.proc.stdout, self.stdout, True)),
            threading.Thread(target=self._drain, args=(self.proc.stderr, self.stderr, False)),
        ]
        for reader in self._readers:
            reader.daemon = True
            reader.start()

    def _drain(self, stream: IO[str], into: list[str], announce: bool) -> None:
        for line in stream:
            into.append(line)
            if announce:
                self._lines.put(line)
        if announce:
            self._lines.put(None)

    def wait_for(self, pattern: re.Pattern[str], timeout_s: float) -> re.Match[str]:
        """The first stdout line from now that matches; ProcessExited if the process ends
        first, AssertionError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(
                    f"not seen within {timeout_s} s: {pattern.pattern}: {self.log()}"
                )
            try:
                line = self._lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                self._lines.put(None)  # still ended for the next caller
                self.proc.wait(STOP_TIMEOUT_S)
                what = " ".join(self.args[3:4])
                raise ProcessExited(f"{what} exited before {pattern.pattern!r}: {self.log()}")
            match = pattern.search(line)
            if match:
                return match

    def log(self) -> str:
        return f"stdout={''.join(self.stdout)!r} stderr={''.join(self.stderr)!r}"

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait(self, timeout_s: float) -> int:
        """Its exit status once it ends by itself (killed after timeout_s: AssertionError)."""
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"still running after {timeout_s} s: {self.log()}") from None
        self._close_streams()
        return self.proc.returncode

    def terminate(self, timeout_s: float = STOP_TIMEOUT_S, sig: int = signal.SIGTERM) -> int:
        """SIGTERM (or sig) and wait; SIGKILL only if it hangs. Returns the exit status."""
        if self.running:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        self.proc.wait()
        self._close_streams()
        return self.proc.returncode

    stop = terminate

    def kill(self) -> int:
        if self.running:
            self.proc.kill()
        self.proc.wait()
        self._close_streams()
        return self.proc.returncode

    def _close_streams(self) -> None:
        for reader in self._readers:
            reader.join(5.0)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None and not stream.closed:
                stream.close()


LEASE_HEADER = "X-Lease-Token"


def take_lease(http: Any, prefix: str = "") -> str:
    """Take the control lease for an httpx client (sync) and send its token from now on, as a
    script does; returns the token."""
    response = http.post(f"{prefix}/lease")
    response.raise_for_status()
    token: str = response.json()["lease_token"]
    http.headers[LEASE_HEADER] = token
    return token


P = TypeVar("P", bound=Process)


@contextlib.contextmanager
def stopping(make: Callable[..., P]) -> Iterator[Callable[..., P]]:
    """A starter of processes (make's arguments) that stops every one it started at the end."""
    started: list[P] = []

    def start(*args: Any, **kwargs: Any) -> P:
        process = make(*args, **kwargs)
        started.append(process)
        return process

    try:
        yield start
    finally:
        for process in started:
            process.terminate()


def cli(*args: str) -> list[str]:
    """The command line of `piezo-console ARGS` with this interpreter."""
    return [sys.executable, "-m", "backend.cli", *args]


class Console(Process):
    """`piezo-console serve --port PORT --data-dir DATA_DIR EXTRA...` (port 0: any), listening
    once built."""

    def __init__(
        self,
        data_dir: Path,
        *extra: str,
        port: int = 0,
        start_timeout_s: float = START_TIMEOUT_S,
    ) -> None:
        self.data_dir = data_dir
        data_dir.mkdir(parents=True, exist_ok=True)
        super().__init__(cli("serve", "--port", str(port), "--data-dir", str(data_dir), *extra))
        try:
            self.port = int(self.wait_for(ADDRESS, start_timeout_s).group(1))
        except ProcessExited:
            self._close_streams()
            raise
        except AssertionError:
            self.kill()
            raise
        self.host = f"127.0.0.1:{self.port}"
        self.url = f"http://{self.host}/"
        self.base_url = f"http://{self.host}"
        self.ws_url = f"ws://{self.host}"

    def audit(self) -> list[dict[str, Any]]:
        """The audit log's entries, oldest first."""
        path = self.data_dir / "audit.jsonl"
        lines = path.read_text(encoding="utf-8").splitlines()
        return [json.loads(line) for line in lines if line.strip()]


EMULATOR_READY = re.compile(r"ready on tcp://127\.0\.0\.1:(\d+)(?: serial://(\S+))? \((\w+)\)")


class Emulator(Process):
    """`piezo-console emulator --port PORT ARGS...`: a board on loopback TCP (and, with
    --serial, a pty), ready once built; `tcp_url`, `serial_url`, `mode` (realtime, lockstep)."""

    def __init__(self, *args: str, port: int = 0, start_timeout_s: float = 30.0) -> None:
        super().__init__(cli("emulator", "--port", str(port), *args))
        try:
            match = self.wait_for(EMULATOR_READY, start_timeout_s)
        except AssertionError:
            self.kill()
            raise
        self.port = int(match.group(1))
        self.mode = match.group(3)
        self.tcp_url = f"tcp://127.0.0.1:{self.port}"
        self.serial_url = f"serial://{match.group(2)}" if match.group(2) else None

    def url(self, link: str) -> str:
        """The board's address on a link: "tcp" or "serial"."""
        url = self.tcp_url if link == "tcp" else self.serial_url
        assert url is not None, f"the emulator has no {link} link"
        return url

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> str:  # type: ignore[override]
        """End it with sig (SIGKILL if it hangs); returns everything it printed."""
        self.terminate(timeout_s, sig)
        return "".join(self.stdout)


IOC_READY = re.compile(r"^piezo-console ioc: serving ")


def free_ca_port() -> int:
    """A loopback port free for TCP and UDP with the next one free for UDP: a CA server's
    port and its repeater's (see ca_env)."""
    import socket

    for _ in range(100):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port > 65000:
            continue
        try:
            for p in (port, port + 1):
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
                    u.bind(("127.0.0.1", p))
        except OSError:
            continue
        return port
    raise RuntimeError("no free port pair for Channel Access")


def ca_env(port: int) -> dict[str, str]:
    """Channel Access on loopback only, on its own server and repeater ports (port, port + 1):
    the IOC, its clients and the repeater of one test or bench, apart from any other."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("EPICS_CA_", "EPICS_CAS_"))}
    env.update(
        EPICS_CA_SERVER_PORT=str(port),
        EPICS_CAS_SERVER_PORT=str(port),
        EPICS_CA_REPEATER_PORT=str(port + 1),
        EPICS_CA_ADDR_LIST="127.0.0.1",
        EPICS_CA_AUTO_ADDR_LIST="NO",
        EPICS_CAS_INTF_ADDR_LIST="127.0.0.1",
        EPICS_CAS_BEACON_ADDR_LIST="127.255.255.255",
        EPICS_CAS_AUTO_BEACON_ADDR_LIST="NO",
    )
    return env


class Repeater(Process):
    """caproto's CA repeater on the env's EPICS_CA_REPEATER_PORT (clients register with it)."""

    def __init__(self, env: dict[str, str]) -> None:
        code = "from caproto.commandline.repeater import main; main()"
        super().__init__([sys.executable, "-c", code], env=env)
        time.sleep(0.3)
        if self.proc.poll() is not None:
            raise ProcessExited(f"the CA repeater ended at once: {''.join(self.stderr)}")


class Ioc(Process):
    """`piezo-console ioc --prefix PREFIX --console URL EXTRA...` with the given CA env, ready
    once it serves."""

    def __init__(self, prefix: str, console_url: str, env: dict[str, str], *extra: str) -> None:
        super().__init__(cli("ioc", "--prefix", prefix, "--console", console_url, *extra), env=env)
        try:
            self.wait_for(IOC_READY, START_TIMEOUT_S)
        except AssertionError:
            self.kill()
            raise
        self.prefix = prefix
