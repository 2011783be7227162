"""`piezo-console bench server [--axes N]`: the console, with one or several simulated axes,
under 20 WebSocket clients.

Starts a real server process on loopback (with N axes: from a console.toml), measures its CPU
(with its control loops' processes) with no clients, then connects the clients for the run and
sends a move every half second (with several axes, a coordinated move of all). Figures, per
axis: the control loop's lag behind the wall clock (median, 99th percentile) and overruns;
samples lost per client (seq gaps); POST to first actuation (as the server measures it); the
server's CPU per client load.
"""

from __future__ import annotations

import asyncio
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

from backend.benchmarks.harness import LEASE_HEADER, Console

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S


async def _client(url: str, stop: asyncio.Event, out: dict[str, Any]) -> None:
    """Reads every axis; counts messages, samples and the samples it never got (seq gaps,
    per axis)."""
    received = messages = 0
    gaps: dict[str, int] = {}
    last: dict[str, int] = {}
    async with websockets.connect(url, max_size=None) as ws:
        while not stop.is_set():
            try:
                text = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            message = json.loads(text)
            axis, samples = message["axis"], message["samples"]
            messages += 1
            received += len(samples)
            gaps.setdefault(axis, 0)
            for s in samples:
                if axis in last and s["seq"] != last[axis] + 1:
                    gaps[axis] += s["seq"] - last[axis] - 1
                last[axis] = s["seq"]
    out.update(messages=messages, samples=received, lost=sum(gaps.values()), lost_by_axis=gaps)


async def _drive(base: str, seconds: float, clients: int, axes: list[str]) -> dict[str, Any]:
    """A move every half second (with several axes: a coordinated move of all of them)."""
    stop = asyncio.Event()
    results: list[dict[str, Any]] = [{} for _ in range(clients)]
    tasks = [
        asyncio.create_task(_client(f"ws://{base}/api/v1/ws/telemetry", stop, r)) for r in results
    ]
    move_ids = []
    refused: list[str] = []
    rng = np.random.default_rng(5)
    async with httpx.AsyncClient(base_url=f"http://{base}", timeout=5.0) as http:
        lease = (await http.post("/api/v1/lease")).json()["lease_token"]
        http.headers[LEASE_HEADER] = lease  # the bench commands as a script does
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            targets = {a: float(rng.uniform(50.0, 450.0)) for a in axes}
            if len(axes) == 1:
                r = await http.post("/api/v1/move", json={"target_um": targets[axes[0]]})
            else:
                r = await http.post("/api/v1/moves", json={"targets_um": targets})
            if r.status_code == 202:
                move_ids.append(r.json()["move_id"])
            else:
                refused.append(f"{r.status_code} {r.text[:200]}")
            await asyncio.sleep(0.5)
        stop.set()
        await asyncio.gather(*tasks)
        latencies = []
        for mid in move_ids:
            info = (await http.get(f"/api/v1/moves/{mid}")).json()
            for record in info.get("axes", {"": info}).values():
                if record.get("command_latency_ms") is not None:
                    latencies.append(record["command_latency_ms"])
        diags = {a: (await http.get(f"/api/v1/axes/{a}/diagnostics")).json() for a in axes}
    return {
        "clients": results,
        "latencies_ms": latencies,
        "diagnostics": diags,
        "moves": len(move_ids),
        "moves_refused": refused,
    }


def write_console_toml(path: Path, axes: int) -> list[str]:
    """A console.toml of `axes` simulated axes (x, y, z, then a3, a4, ...)."""
    names = ["x", "y", "z", *(f"a{i}" for i in range(3, axes))][:axes]
    path.write_text(
        "".join(f'[axes.{n}]\nstage = "sim"\nseed = {i}\n' for i, n in enumerate(names))
    )
    return names


def run_bench(
    clients: int = 20, seconds: float = 60.0, idle_s: float = 10.0, axes: int = 1
) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "console.toml"
        names = write_console_toml(config, axes)
        extra = ("--no-viser",) if axes == 1 else ("--no-viser", "--config", str(config))
        console = Console(Path(tmp) / "data", *extra)
        try:
            time.sleep(1.0)
            # The server and its control loops' processes: the console's whole cost.
            loops = [
                int(httpx.get(f"{console.base_url}/api/v1/axes/{a}/diagnostics").json()["loop_pid"])
                for a in names
            ]
            pids = (console.pid, *loops)

            def cpu() -> float:
                return sum(_cpu_s(pid) for pid in pids)

            c0, t0 = cpu(), time.monotonic()
            time.sleep(idle_s)
            idle_cores = (cpu() - c0) / (time.monotonic() - t0)
            c1, t1 = cpu(), time.monotonic()
            run = asyncio.run(_drive(console.host, seconds, clients, names))
            busy_cores = (cpu() - c1) / (time.monotonic() - t1)
        finally:
            console.terminate()
    lat = np.array(run["latencies_ms"]) if run["latencies_ms"] else np.zeros(1)
    per = run["clients"]
    diags = run["diagnostics"]
    first = diags[names[0]]
    rates = [c["samples"] / seconds for c in per]
    return {
        "clients": clients,
        "seconds": seconds,
        "axes": names,
        "lag_median_ms": first["lag_median_ms"],
        "lag_p99_ms": first["lag_p99_ms"],
        "lag_max_ms": first["lag_max_ms"],
        "overruns": first["overruns"],
        "ticks": first["ticks"],
        "per_axis": {
            a: {
                "lag_median_ms": d["lag_median_ms"],
                "lag_p99_ms": d["lag_p99_ms"],
                "lag_max_ms": d["lag_max_ms"],
                "overruns": d["overruns"],
                "ticks": d["ticks"],
                "samples_lost_per_client": [c["lost_by_axis"].get(a, 0) for c in per],
                "recorder_lost_samples": d["recorder_lost_samples"],
            }
            for a, d in diags.items()
        },
        "samples_lost_per_client": [c["lost"] for c in per],
        "messages_per_s_per_client": float(np.mean([c["messages"] / seconds for c in per])),
        "samples_per_s_per_client": float(np.mean(rates)),
        "moves": run["moves"],
        "moves_refused": len(run["moves_refused"]),
        "refusals": run["moves_refused"][:5],
        "command_latency_median_ms": float(np.median(lat)),
        "command_latency_p95_ms": float(np.percentile(lat, 95)),
        "server_cpu_idle_cores": idle_cores,
        "server_cpu_with_clients_cores": busy_cores,
        "clients_cost_cores": busy_cores - idle_cores,
        "recorder_lost_samples": sum(d["recorder_lost_samples"] for d in diags.values()),
    }


def format_table(r: dict[str, Any]) -> str:
    lost = r["samples_lost_per_client"]
    return "\n".join(
        [
            f"{len(r['axes'])} axis(es) ({', '.join(r['axes'])}), {r['clients']} WebSocket clients "
            f"for {r['seconds']:.0f} s, a move every 0.5 s (coordinated, with several axes) "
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
            f"  recorder lost samples: {r['recorder_lost_samples']}; moves refused: "
            f"{r['moves_refused']} {r['refusals']}",
            *(
                f"  axis {a}: loop lag median {x['lag_median_ms']:.2f} ms, p99 "
                f"{x['lag_p99_ms']:.2f} ms, max {x['lag_max_ms']:.1f} ms; overruns "
                f"{x['overruns']} of {x['ticks']} ticks; samples lost per client: max "
                f"{max(x['samples_lost_per_client'])}, total {sum(x['samples_lost_per_client'])}"
                for a, x in r["per_axis"].items()
            ),
        ]
    )
