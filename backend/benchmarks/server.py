"""`piezo-console bench server`: the console under 20 WebSocket clients.

Starts a real server process on loopback, measures its CPU (with its control loop's process)
with no clients, then connects the
clients for the run and sends a move every half second. Figures: the control loop's lag behind
the wall clock (median, 99th percentile) and overruns; samples lost per client (seq gaps);
POST /move to first actuation (as the server measures it); the server's CPU per client load.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S


def _start_server(data_dir: Path, *extra: str) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "backend.cli",
            "serve",
            "--port",
            "0",
            "--data-dir",
            str(data_dir),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    match = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
    if not match:
        proc.kill()
        err = proc.stderr.read() if proc.stderr else ""
        raise RuntimeError(f"server did not start: {line!r} {err}")
    return proc, f"127.0.0.1:{match.group(1)}"


async def _client(url: str, stop: asyncio.Event, out: dict[str, Any]) -> None:
    gaps = received = messages = 0
    last = None
    async with websockets.connect(url, max_size=None) as ws:
        while not stop.is_set():
            try:
                text = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            samples = json.loads(text)["samples"]
            messages += 1
            received += len(samples)
            for s in samples:
                if last is not None and s["seq"] != last + 1:
                    gaps += s["seq"] - last - 1
                last = s["seq"]
    out.update(messages=messages, samples=received, lost=gaps)


async def _drive(base: str, seconds: float, clients: int) -> dict[str, Any]:
    stop = asyncio.Event()
    results: list[dict[str, Any]] = [{} for _ in range(clients)]
    tasks = [
        asyncio.create_task(_client(f"ws://{base}/api/v1/ws/telemetry", stop, r)) for r in results
    ]
    move_ids = []
    rng = np.random.default_rng(5)
    async with httpx.AsyncClient(base_url=f"http://{base}", timeout=5.0) as http:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            target = float(rng.uniform(50.0, 450.0))
            r = await http.post("/api/v1/move", json={"target_um": target})
            if r.status_code == 202:
                move_ids.append(r.json()["move_id"])
            await asyncio.sleep(0.5)
        stop.set()
        await asyncio.gather(*tasks)
        latencies = []
        for mid in move_ids:
            info = (await http.get(f"/api/v1/moves/{mid}")).json()
            if info.get("command_latency_ms") is not None:
                latencies.append(info["command_latency_ms"])
        diag = (await http.get("/api/v1/diagnostics")).json()
    return {
        "clients": results,
        "latencies_ms": latencies,
        "diagnostics": diag,
        "moves": len(move_ids),
    }


def _loop_pid(base: str) -> int:
    diag = httpx.get(f"http://{base}/api/v1/diagnostics", timeout=5.0).json()
    return int(diag["loop_pid"])


def run_bench(clients: int = 20, seconds: float = 60.0, idle_s: float = 10.0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        proc, base = _start_server(Path(tmp))
        try:
            time.sleep(1.0)
            # The server and its control loop's process: the console's whole cost.
            pids = (proc.pid, _loop_pid(base))

            def cpu() -> float:
                return sum(_cpu_s(pid) for pid in pids)

            c0, t0 = cpu(), time.monotonic()
            time.sleep(idle_s)
            idle_cores = (cpu() - c0) / (time.monotonic() - t0)
            c1, t1 = cpu(), time.monotonic()
            run = asyncio.run(_drive(base, seconds, clients))
            busy_cores = (cpu() - c1) / (time.monotonic() - t1)
        finally:
            proc.terminate()
            proc.wait(10)
    lat = np.array(run["latencies_ms"]) if run["latencies_ms"] else np.zeros(1)
    per = run["clients"]
    diag = run["diagnostics"]
    rates = [c["samples"] / seconds for c in per]
    return {
        "clients": clients,
        "seconds": seconds,
        "lag_median_ms": diag["lag_median_ms"],
        "lag_p99_ms": diag["lag_p99_ms"],
        "lag_max_ms": diag["lag_max_ms"],
        "overruns": diag["overruns"],
        "ticks": diag["ticks"],
        "samples_lost_per_client": [c["lost"] for c in per],
        "messages_per_s_per_client": float(np.mean([c["messages"] / seconds for c in per])),
        "samples_per_s_per_client": float(np.mean(rates)),
        "moves": run["moves"],
        "command_latency_median_ms": float(np.median(lat)),
        "command_latency_p95_ms": float(np.percentile(lat, 95)),
        "server_cpu_idle_cores": idle_cores,
        "server_cpu_with_clients_cores": busy_cores,
        "clients_cost_cores": busy_cores - idle_cores,
        "recorder_lost_samples": diag["recorder_lost_samples"],
    }


def format_table(r: dict[str, Any]) -> str:
    lost = r["samples_lost_per_client"]
    return "\n".join(
        [
            f"{r['clients']} WebSocket clients for {r['seconds']:.0f} s, a move every 0.5 s "
            f"({r['moves']} moves):",
            f"  control loop lag behind the wall clock: median {r['lag_median_ms']:.2f} ms "
            f"[<= 2], p99 {r['lag_p99_ms']:.2f} ms [<= 20], max {r['lag_max_ms']:.1f} ms; "
            f"overruns {r['overruns']} of {r['ticks']} ticks",
            f"  samples lost per client: max {max(lost)}, total {sum(lost)} [0]; "
            f"{r['messages_per_s_per_client']:.1f} messages/s and "
            f"{r['samples_per_s_per_client']:.0f} samples/s per client",
            f"  POST /move to first actuation: median {r['command_latency_median_ms']:.2f} ms, "
            f"p95 {r['command_latency_p95_ms']:.2f} ms [<= 20]",
            f"  server CPU: {r['server_cpu_idle_cores']:.2f} cores idle, "
            f"{r['server_cpu_with_clients_cores']:.2f} with clients: the clients cost "
            f"{r['clients_cost_cores']:.2f} cores [<= 0.5]",
            f"  recorder lost samples: {r['recorder_lost_samples']}",
        ]
    )
