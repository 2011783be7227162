"""`piezo-console bench soak [--minutes M]`: the recorder and its store over a long run, and a
server killed mid-move.

A real server on loopback with a fresh data directory; 20 WebSocket clients read the telemetry
while a script moves the stage every 1.5 s to seeded random targets for --minutes (default 10).
Then:
- **memory**: the server process's resident set after the first 30 s and at the end;
- **the store consistent**: every finished move in the index lies inside a run of its axis whose
  telemetry is on disk with the samples the index says it has, and every line of the audit log
  parses and is in the audit index;
- **bytes per recorded hour**: telemetry on disk over the run's length;
- **a SIGKILL mid-move**: the server killed 0.8 s into a 200 um/s jog and started again on
  the same data directory: the run is listed as interrupted, and its telemetry ends no more
  than this much before the last state the script saw.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pyarrow.parquet as pq

from backend.benchmarks.harness import LEASE_HEADER, Console
from backend.benchmarks.server import _client

MOVE_EVERY_S = 1.5
WARM_S = 30.0
KILL_AFTER_RENEWALS = 4  # 0.8 s into a 200 um/s jog


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for {pid}")


def _all(http: httpx.Client, path: str, **params: Any) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    while True:
        page = http.get(path, params={**params, "limit": 1000, "offset": len(rows)})
        page.raise_for_status()
        got = page.json()
        rows += got
        if len(got) < 1000:
            return rows


async def _soak(console: Console, seconds: float, clients: int) -> dict[str, Any]:
    stop = asyncio.Event()
    results: list[dict[str, Any]] = [{} for _ in range(clients)]
    url = f"{console.ws_url}/api/v1/ws/telemetry"
    tasks = [asyncio.create_task(_client(url, stop, r)) for r in results]
    rng = np.random.default_rng(9)
    refused: list[str] = []
    moves = 0
    rss_warm = None
    t0 = time.monotonic()
    async with httpx.AsyncClient(base_url=console.base_url, timeout=10.0) as http:
        http.headers[LEASE_HEADER] = (await http.post("/api/v1/lease")).json()["lease_token"]
        while (now := time.monotonic()) < t0 + seconds:
            if rss_warm is None and now >= t0 + WARM_S:
                rss_warm = _rss_mb(console.pid)
            r = await http.post("/api/v1/move", json={"target_um": float(rng.uniform(20, 460))})
            if r.status_code == 202:
                moves += 1
            else:
                refused.append(f"{r.status_code} {r.text[:200]}")
            await asyncio.sleep(MOVE_EVERY_S)
        await asyncio.sleep(2.0)  # the last run ends a second after the stage rests
    stop.set()
    await asyncio.gather(*tasks)
    return {
        "moves_sent": moves,
        "refused": refused[:5],
        "rss_warm_mb": rss_warm if rss_warm is not None else _rss_mb(console.pid),
        "rss_end_mb": _rss_mb(console.pid),
        "ws_samples_lost": sum(c["lost"] for c in results),
        "seconds": time.monotonic() - t0,
    }


def _consistency(console: Console) -> dict[str, Any]:
    with httpx.Client(base_url=f"{console.base_url}/api/v1", timeout=30.0) as http:
        runs = _all(http, "/runs")
        moves = _all(http, "/moves")
        audit_index = _all(http, "/audit")
        telemetry_mb = http.get("/health").json()["telemetry_mb"]
        bad_runs = []
        for run in runs:
            data = http.get(f"/runs/{run['run_id']}/telemetry.parquet")
            rows = pq.read_table(io.BytesIO(data.content)).num_rows if data.is_success else -1
            if rows != run["samples"] or run["status"] != "complete":
                bad_runs.append((run["run_id"], run["status"], run["samples"], rows))
    by_axis: dict[str, list[tuple[float, float]]] = {}
    for run in runs:
        by_axis.setdefault(run["axis"], []).append((run["started_wall"], run["ended_wall"] or 0))
    orphans = [
        m["move_id"]
        for m in moves
        if m["status"] == "settled"
        and not any(a - 0.5 <= m["received_wall"] <= b for a, b in by_axis.get(m["axis"], []))
    ]
    lines = (console.data_dir / "audit.jsonl").read_text(encoding="utf-8").splitlines()
    unreadable = 0
    for line in lines:
        try:
            json.loads(line)
        except ValueError:
            unreadable += 1
    return {
        "runs": len(runs),
        "moves_indexed": len(moves),
        "moves_settled": sum(m["status"] == "settled" for m in moves),
        "runs_inconsistent": bad_runs[:5],
        "runs_inconsistent_count": len(bad_runs),
        "moves_without_telemetry": orphans[:5],
        "moves_without_telemetry_count": len(orphans),
        "audit_lines": len(lines),
        "audit_unreadable": unreadable,
        "audit_indexed": len(audit_index),
        "telemetry_mb": telemetry_mb,
    }


def _killed_mid_move(data_dir: Path) -> dict[str, Any]:
    """A jog is the motion killed: it lasts as long as it is renewed, so the server surely dies
    in motion with its run open (a move of a few hundred um is over in about 0.2 s, which is
    the recorder's period: killed that early, its run had not been written at all)."""
    console = Console(data_dir, "--no-viser")
    with (
        contextlib.ExitStack() as cleanup,
        httpx.Client(base_url=f"{console.base_url}/api/v1", timeout=10.0) as http,
    ):
        cleanup.callback(console.kill)  # whatever happens, no console is left running
        before = {r["run_id"] for r in _all(http, "/runs")}
        http.headers[LEASE_HEADER] = http.post("/lease").json()["lease_token"]
        move_id = http.post("/move", json={"target_um": 30.0}).json()["move_id"]
        deadline = time.monotonic() + 10.0
        while http.get(f"/moves/{move_id}").json()["status"] in ("queued", "moving"):
            if time.monotonic() > deadline:
                raise RuntimeError(f"the move to 30 um did not end: {http.get('/state').text}")
            time.sleep(0.05)
        for _ in range(KILL_AFTER_RENEWALS):
            jog = http.post("/jog/continuous", json={"velocity_um_s": 200.0})
            if jog.status_code != 202:
                raise RuntimeError(f"jog refused: {jog.status_code} {jog.text}")
            time.sleep(0.2)
        last = http.get("/state").json()
        console.kill()
    again = Console(data_dir, "--no-viser")
    try:
        with httpx.Client(base_url=f"{again.base_url}/api/v1", timeout=10.0) as http:
            runs = [r for r in _all(http, "/runs") if r["run_id"] not in before]
            cut = max(runs, key=lambda r: r["started_wall"])
            table = pq.read_table(
                io.BytesIO(http.get(f"/runs/{cut['run_id']}/telemetry.parquet").content)
            )
    finally:
        again.terminate()
    recorded_until = float(table.column("t_s").to_numpy()[-1])
    return {
        "mode_at_kill": last["mode"],
        "runs_of_this_start": len(runs),
        "status_after_restart": cut["status"],
        "last_state_time_s": last["time_s"],
        "recorded_until_s": recorded_until,
        # The recorder may persist a sample or two after the last state was read (the kill
        # comes a moment later): nothing lost then, not a negative loss (-0.001 s failed a test).
        "lost_s": max(0.0, last["time_s"] - recorded_until),
    }


def run_bench(minutes: float = 10.0, clients: int = 20) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-soak-") as tmp:
        data_dir = Path(tmp) / "data"
        console = Console(data_dir, "--no-viser")
        try:
            soak = asyncio.run(_soak(console, minutes * 60.0, clients))
            store = _consistency(console)
        finally:
            console.terminate()
        kill = _killed_mid_move(data_dir)
    hours = soak["seconds"] / 3600
    return {
        "minutes": minutes,
        "clients": clients,
        **soak,
        "rss_growth_mb": soak["rss_end_mb"] - soak["rss_warm_mb"],
        "store": store,
        "telemetry_mb_per_hour": store["telemetry_mb"] / hours,
        "sigkill": kill,
    }


def format_table(r: dict[str, Any]) -> str:
    s, k = r["store"], r["sigkill"]
    consistent = (
        s["runs_inconsistent_count"] == 0
        and s["moves_without_telemetry_count"] == 0
        and s["audit_unreadable"] == 0
        and s["audit_indexed"] == s["audit_lines"]
    )
    lines = [
        f"{r['minutes']:g} min, a move every {MOVE_EVERY_S} s ({r['moves_sent']} moves, "
        f"{len(r['refused'])} refused), {r['clients']} WebSocket clients "
        f"({r['ws_samples_lost']} samples lost):",
        f"  server RSS {r['rss_warm_mb']:.1f} MB after {WARM_S:.0f} s, {r['rss_end_mb']:.1f} MB at "
        f"the end: growth {r['rss_growth_mb']:+.1f} MB  [issue: under 5 MB]",
        f"  store {'consistent' if consistent else 'NOT consistent'}: {s['runs']} runs, each "
        f"complete with its samples on disk ({s['runs_inconsistent_count']} not); "
        f"{s['moves_indexed']} moves indexed, {s['moves_without_telemetry_count']} settled ones "
        f"outside a recorded run; audit log {s['audit_lines']} lines, {s['audit_unreadable']} "
        f"unreadable, {s['audit_indexed']} indexed",
        f"  telemetry {s['telemetry_mb']:.1f} MB on disk: {r['telemetry_mb_per_hour']:.1f} MB per "
        "hour of this duty",
        f"SIGKILL 0.8 s into a jog (mode {k['mode_at_kill']}), then a restart: run "
        f"{k['status_after_restart']}, telemetry "
        f"up to {k['lost_s']:.2f} s before the last state seen  [issue: at most 1 s lost]",
    ]
    return "\n".join(lines)
