"""The compose demo, end to end, as CI runs it: a Docker engine (started here if none answers),
the base image (a local Debian stand-in where none can be pulled), the image built, the emulator
and the console brought up with host networking, the health check, the page and its assets, live
telemetry, a move through the API to within 10 nm, and everything torn down: no container,
volume or dockerd of ours left behind.

Set PIEZO_SKIP_DOCKER=1 to skip it on a machine that cannot run Docker (it fails otherwise:
a smoke test that passes without running proves nothing). Timings go to artifacts/.
"""

from __future__ import annotations

import itertools
import json
import os
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest

from backend.benchmarks.harness import free_ca_port
from backend.client import ConsoleClient, ConsoleError

REPO = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO / "docker" / "compose.yaml"
ENGINE_DIR = Path(os.environ.get("PIEZO_DOCKER_DIR", "/var/tmp/piezo-console-docker"))
BASE_IMAGE = "python:3.12-slim"
TIMINGS = REPO / "artifacts" / "docker-smoke.json"
TOLERANCE_NM = 10.0 * (1 + 1e-6)
HEALTHY_TIMEOUT_S = 180.0

pytestmark = [
    pytest.mark.docker,
    pytest.mark.timeout(2400),
    pytest.mark.skipif(
        os.environ.get("PIEZO_SKIP_DOCKER") == "1", reason="PIEZO_SKIP_DOCKER=1 (asked to skip)"
    ),
]


def run(
    args: list[str], env: dict[str, str], timeout_s: float, check: bool = True
) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        args, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
    )
    if check and result.returncode != 0:
        raise AssertionError(
            f"{' '.join(args)} exited {result.returncode}\n"
            f"stdout: {result.stdout[-3000:]}\nstderr: {result.stderr[-3000:]}"
        )
    return result


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def dockerd_pid() -> int | None:
    try:
        pid = int((ENGINE_DIR / "dockerd.pid").read_text().strip())
        os.kill(pid, 0)
    except (OSError, ValueError):
        return None
    return pid


@dataclass
class Engine:
    env: dict[str, str]
    started_pid: int | None  # the dockerd this test started (and so stops), if any
    timings_s: dict[str, float] = field(default_factory=dict)


@pytest.fixture(scope="module")
def engine() -> Iterator[Engine]:
    env = dict(os.environ)
    before = dockerd_pid()
    t0 = time.monotonic()
    out = run(["bash", "docker/engine.sh", "start", str(ENGINE_DIR)], env, 120).stdout
    line = out.strip().splitlines()[-1]
    assert line.startswith("DOCKER_HOST="), out
    env["DOCKER_HOST"] = line.removeprefix("DOCKER_HOST=")
    after = dockerd_pid()
    engine = Engine(env, after if after is not None and after != before else None)
    engine.timings_s["engine_start"] = time.monotonic() - t0
    yield engine
    if engine.started_pid is not None:
        run(["bash", "docker/engine.sh", "stop", str(ENGINE_DIR)], env, 60)
        with pytest.raises(ProcessLookupError):
            os.kill(engine.started_pid, 0)


def test_the_compose_demo_builds_comes_up_and_moves_the_stage_within_10_nm(
    engine: Engine,
) -> None:
    env = engine.env
    timings = engine.timings_s
    project = f"pvcsmoke{os.getpid()}"
    console_port, emulator_port, ca_port = free_port(), free_port(), free_ca_port()
    env |= {
        "PIEZO_CONSOLE_PORT": str(console_port),
        "PIEZO_EMULATOR_PORT": str(emulator_port),
        "EPICS_CA_SERVER_PORT": str(ca_port),
        "PIEZO_IOC_PREFIX": "SMOKE:",
    }
    env.pop("PIEZO_CONSOLE_TOKEN", None)
    compose = ["docker-compose", "-p", project, "-f", str(COMPOSE_FILE)]
    started = time.monotonic()

    t0 = time.monotonic()
    base = run(["bash", "docker/make-standin-base.sh", BASE_IMAGE], env, 900).stdout.strip()
    timings["base_image"] = time.monotonic() - t0

    t0 = time.monotonic()
    run([*compose, "build"], env, 1500)
    timings["build"] = time.monotonic() - t0
    try:
        t0 = time.monotonic()
        run([*compose, "up", "-d"], env, 300)
        console_id = run([*compose, "ps", "-q", "console"], env, 60).stdout.strip()
        health = wait_healthy(console_id, env)
        timings["up_to_healthy"] = time.monotonic() - t0
        assert health == "healthy", run([*compose, "logs"], env, 60).stdout[-3000:]

        logs = run([*compose, "logs", "console"], env, 60).stdout
        assert f"stage: tcp://127.0.0.1:{emulator_port}" in logs, logs[-2000:]
        user = run(["docker", "exec", console_id, "id", "-u"], env, 60).stdout.strip()
        assert user != "0", "the console runs as root in the image"

        base_url = f"http://127.0.0.1:{console_port}"
        for asset in ("/", "/vendor/uplot/uPlot.iife.min.js", "/static/console.js"):
            response = httpx.get(base_url + asset, timeout=10)
            assert response.status_code == 200, (asset, response.text[:200])

        t0 = time.monotonic()
        with ConsoleClient(base_url, client_id="smoke") as console:
            health = console.health()
            assert (health["status"], health["data_dir"]) == ("ok", "/data"), health
            assert health["telemetry_mb"] >= 0.0
            samples = list(itertools.islice(console.telemetry(), 50))
            assert [s["seq"] for s in samples] == list(
                range(samples[0]["seq"], samples[0]["seq"] + 50)
            )
            try:
                metrics = console.move(target_um=123.45, timeout_s=30)
                state = console.state()
                back = console.move(by_um=-100.0, timeout_s=30)
                final = console.state()
            except ConsoleError as exc:
                raise AssertionError(f"{exc}\n{fault_evidence(console)}") from exc
        timings["moves"] = time.monotonic() - t0
        assert metrics["settled"] and abs(metrics["final_error_nm"]) <= TOLERANCE_NM, metrics
        assert state["mode"] == "holding" and abs(state["error_nm"]) <= TOLERANCE_NM, state
        assert abs(state["position_um"] - 123.45) * 1e3 <= TOLERANCE_NM, state
        assert back["settled"] and abs(final["position_um"] - 23.45) * 1e3 <= TOLERANCE_NM

        t0 = time.monotonic()
        readback = move_over_epics(ca_port, "SMOKE:x", 60.0)
        timings["ioc_move"] = time.monotonic() - t0
        assert abs(readback - 60.0) * 1e3 <= TOLERANCE_NM, readback
    finally:
        t0 = time.monotonic()
        run([*compose, "down", "-v", "--remove-orphans", "-t", "20"], env, 300)
        timings["down"] = time.monotonic() - t0
        left = run(
            ["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"],
            env,
            60,
        ).stdout.split()
        volumes = run(
            [
                "docker",
                "volume",
                "ls",
                "-q",
                "--filter",
                f"label=com.docker.compose.project={project}",
            ],
            env,
            60,
        ).stdout.split()
        timings["total"] = time.monotonic() - started + timings["engine_start"]
        TIMINGS.parent.mkdir(parents=True, exist_ok=True)
        TIMINGS.write_text(json.dumps({"base": base, "seconds": timings}, indent=2) + "\n")
    assert left == [] and volumes == [], f"left behind: containers {left}, volumes {volumes}"
    with (
        pytest.raises(ConsoleError),
        ConsoleClient(f"http://127.0.0.1:{console_port}", timeout_s=2) as gone,
    ):
        gone.health()


def move_over_epics(ca_port: int, record: str, target_um: float) -> float:
    """The ioc service's motor record, from the host: a put to .VAL that completes when the
    move has settled, then .RBV (caproto's synchronous client, which needs no repeater: not
    asked to start one, it leaves no socket behind)."""
    from caproto.sync.client import read, write

    from backend.benchmarks.harness import ca_env

    env = ca_env(ca_port)
    saved = dict(os.environ)
    os.environ.update({k: v for k, v in env.items() if k.startswith("EPICS_")})
    try:
        deadline = time.monotonic() + 60.0
        while True:  # the ioc service starts once the console is healthy: its TCP port
            try:
                socket.create_connection(("127.0.0.1", ca_port), 1.0).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the ioc service does not listen"
                time.sleep(0.5)
        write(f"{record}.VAL", target_um, notify=True, timeout=30, repeater=False)
        return float(read(f"{record}.RBV", repeater=False).data[0])
    finally:
        os.environ.clear()
        os.environ.update(saved)


def fault_evidence(console: ConsoleClient) -> str:
    """What a failed move leaves to read, in the failure's message (the volume with the
    recorded runs is removed with the stack): the loop's diagnostics and, from the last run,
    the 1 ms samples around the first that left the target's neighbourhood or the sensor."""
    lines = []
    try:
        # Last in the message: a CI report keeps a failure's head and tail.
        last = [f"diagnostics: {json.dumps(console.diagnostics())}", f"state: {console.state()}"]
        run = console.latest_run(timeout_s=5)
        if run is None:
            return "\n".join([*lines, "no run recorded", *last])
        t = console.run_telemetry(run["run_id"])
    except ConsoleError as exc:
        return "\n".join([*lines, f"no evidence: {exc}"])
    names = ("t_s", "target_um", "position_um", "vcm_voltage_v", "coil_current_a", "mode")
    names = tuple(n for n in names if n in t)
    position, target = t["position_um"], t["target_um"]
    faulted = t["mode"] == "fault"
    beyond = (position - target) * np.sign(target - position[0]) > 5.0  # overshot by 5 um
    first = int(faulted.argmax()) if faulted.any() else int(beyond.argmax())
    lines.append(
        f"run {run['run_id']}: {len(position)} samples; the first in fault "
        f"(or 5 um past its target): {first}"
    )
    lines.append("  ".join(names))
    for i in range(max(0, first - 60), min(len(position), first + 40)):
        lines.append("  ".join(str(t[n][i]) for n in names))
    return "\n".join([*lines, *last])


def wait_healthy(container: str, env: dict[str, str]) -> str:
    """The container's health status once it is no longer 'starting' (or at the timeout)."""
    deadline = time.monotonic() + HEALTHY_TIMEOUT_S
    status = "unknown"
    while time.monotonic() < deadline:
        status = run(
            ["docker", "inspect", "--format", "{{.State.Health.Status}}", container], env, 60
        ).stdout.strip()
        if status in ("healthy", "unhealthy"):
            return status
        time.sleep(1.0)
    return status
