"""`piezo-console bench realtime`: the console driving a board on its own clock, on a busy host.

As a user with a board would run it: `piezo-console emulator --realtime` and `piezo-console
serve --stage tcp://...` as processes of their own, 20 WebSocket clients reading telemetry, the
recorder on, and two CPU hogs beside them (as many as this machine has cores, by default). A
move every 1.5 s to a seeded random target; each move's settle time and final error come from
the console's own move records. The same moves then run with the emulator in lockstep (the
board waiting for the console: what the tests and the simulated-time benchmarks do), and the
two are printed side by side with the host's late-tick distribution and how often and how deep
the board played its horizon of planned commands. Last, the whole console (loop process and
server) is frozen (SIGSTOP) for longer than the horizon in the middle of a move: the board must
zero its drives within the horizon plus one tick, and the console must name the cause.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

from backend.benchmarks.harness import Console, Emulator, Process, take_lease

PY = sys.executable
HORIZON_LINE = re.compile(r"horizon ran out at tick (\d+): drives at zero (\d+) ms after")
MOVE_PERIOD_S = 1.5
SETTLE_LIMIT_S = 1.5
TOLERANCE_NM = 10.0 * (1 + 1e-6)


def _hogs(count: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([PY, "-c", "while True: pass"]) for _ in range(count)]


async def _reader(url: str, stop: asyncio.Event, out: dict[str, int]) -> None:
    last: dict[str, int] = {}
    out.update(samples=0, lost=0)
    async with websockets.connect(url, max_size=None) as ws:
        while not stop.is_set():
            try:
                text = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            message = json.loads(text)
            axis = message.get("axis", "")
            for s in message.get("samples", ()):
                if axis in last and s["seq"] != last[axis] + 1:
                    out["lost"] += s["seq"] - last[axis] - 1
                last[axis] = s["seq"]
                out["samples"] += 1


def _readers(base: str, clients: int, stop: threading.Event) -> tuple[threading.Thread, list]:
    results: list[dict[str, int]] = [{} for _ in range(clients)]

    def run() -> None:
        async def main() -> None:
            done = asyncio.Event()
            tasks = [
                asyncio.create_task(_reader(f"ws://{base}/api/v1/ws/telemetry", done, r))
                for r in results
            ]
            while not stop.is_set():
                await asyncio.sleep(0.1)
            done.set()
            await asyncio.gather(*tasks, return_exceptions=True)

        asyncio.run(main())

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, results


def _moves(http: httpx.Client, targets: dict[str, list[float]]) -> dict[str, Any]:
    """A move every 1.5 s on each axis (its own targets); each record as the console reports
    it. After a fault: reset that axis. The figures over every axis, and per axis."""
    faults: dict[str, list[str]] = {a: [] for a in targets}
    ids: dict[str, list[str]] = {a: [] for a in targets}
    sent: dict[str, list[float]] = {a: [] for a in targets}  # s after t0 each move was sent
    refusals: list[str] = []
    t0 = time.monotonic()
    count = len(next(iter(targets.values())))
    late: list[float] = []  # s each move went after its slot: the sender's own lateness
    for k in range(count):
        due = t0 + k * MOVE_PERIOD_S
        time.sleep(max(0.0, due - time.monotonic()))
        for axis, axis_targets in targets.items():
            try:
                state = http.get(f"/axes/{axis}/state").json()
                if state["mode"] in ("fault", "estop"):
                    faults[axis].append(str(state["fault"]))
                    http.post(f"/axes/{axis}/reset")
                    time.sleep(0.2)
                # Never less than the period after this axis's last move: a sender that was
                # late (starved beside the console) must not shorten the time the move before
                # had to settle, or its miss is the bench's, not the console's.
                if sent[axis]:
                    time.sleep(max(0.0, t0 + sent[axis][-1] + MOVE_PERIOD_S - time.monotonic()))
                sent[axis].append(time.monotonic() - t0)
                late.append(sent[axis][-1] - k * MOVE_PERIOD_S)
                r = http.post(f"/axes/{axis}/move", json={"target_um": axis_targets[k]})
            except httpx.HTTPError as exc:  # a console too starved to answer: a move not made
                if len(sent[axis]) == len(ids[axis]):
                    sent[axis].append(time.monotonic() - t0)
                ids[axis].append("")
                refusals.append(f"{axis}: no answer ({type(exc).__name__})")
                continue
            ids[axis].append(r.json()["move_id"] if r.status_code == 202 else "")
            if r.status_code != 202:
                refusals.append(f"{axis}: {r.status_code} {r.text[:200]}")
    time.sleep(MOVE_PERIOD_S + 0.5)
    per_axis = {}
    for axis in targets:
        state = http.get(f"/axes/{axis}/state").json()
        if state["mode"] in ("fault", "estop"):
            faults[axis].append(str(state["fault"]))
        records = [_record(http, axis, move_id) for move_id in ids[axis]]
        for k, record in enumerate(records):  # when it was sent, and how long it had
            record["sent_s"] = sent[axis][k]
            record["had_s"] = sent[axis][k + 1] - sent[axis][k] if k + 1 < len(records) else None
        per_axis[axis] = _figures(records, faults[axis])
    every = _figures(
        [r for x in per_axis.values() for r in x.pop("records")],
        [f for x in faults.values() for f in x],
    )
    every.pop("records")
    lateness = np.array(late) if late else np.array([np.nan])
    every["sender_late_p99_s"] = float(np.nanpercentile(lateness, 99))
    every["sender_late_max_s"] = float(np.nanmax(lateness))
    return {**every, "refusals": refusals[:20], "per_axis": per_axis}


def _record(http: httpx.Client, axis: str, move_id: str) -> dict[str, Any]:
    if not move_id:
        return {"status": "refused", "metrics": None}
    record: dict[str, Any] = {}
    for _ in range(50):
        record = http.get(f"/axes/{axis}/moves/{move_id}").json()
        if record["status"] not in ("queued", "moving") and record["metrics"] is not None:
            break
        if record["status"] not in ("queued", "moving", "settled"):
            break
        time.sleep(0.05)
    return record


def _figures(records: list[dict[str, Any]], faults: list[str]) -> dict[str, Any]:
    settle = []
    settled = 0
    misses = []  # the moves that did not settle in time, as the console reported them
    for record in records:
        m = record.get("metrics") or {}
        s = m.get("settle_s")
        error = m.get("final_error_nm")
        if (
            s is not None
            and s <= SETTLE_LIMIT_S
            and error is not None
            and abs(error) <= TOLERANCE_NM
        ):
            settled += 1
            settle.append(s)
        else:
            misses.append(
                {
                    "move_id": record.get("move_id"),
                    "status": record.get("status"),
                    "reason": record.get("reason"),
                    "target_um": record.get("target_um"),
                    "start_um": record.get("start_um"),
                    "settle_s": s,
                    "final_error_nm": error,
                    "rough_s": m.get("rough_s"),
                    "pulses": m.get("pulses"),
                    "sent_s": record.get("sent_s"),  # after the first move was sent
                    "had_s": record.get("had_s"),  # until the next move was sent
                }
            )
    arr = np.array(settle)
    return {
        "moves": len(records),
        "settled_within_1_5_s": settled,
        "settled_share": settled / max(len(records), 1),
        "settle_p50_s": float(np.median(arr)) if settle else math.nan,
        "settle_p95_s": float(np.percentile(arr, 95)) if settle else math.nan,
        "faults": len(faults),
        "fault_reasons": faults[:20],
        "misses": misses[:20],
        "records": records,
    }


def _stall(http: httpx.Client, emulator: Emulator, server_pid: int) -> dict[str, Any]:
    """Freeze the whole console (its loop process and the server, whose watchdog would
    otherwise replace the loop within 50 ms) mid-move for longer than the horizon; what the
    board did. A stall that could not be set up (the stage would not reset or move) is
    reported as such."""
    before = http.get("/state").json()
    reset = http.post("/reset")
    r = http.post("/move", json={"target_um": 50.0})
    time.sleep(1.0)
    second = http.post("/move", json={"target_um": 450.0})
    time.sleep(0.05)  # in the rough move, driving
    frozen_in = http.get("/state").json()["mode"]
    diag = http.get("/diagnostics").json()
    pid = int(diag["loop_pid"])
    horizon_ms = int(diag["horizon_ticks"])
    freeze_s = (horizon_ms + 50) * 1e-3  # longer than the horizon
    os.kill(pid, signal.SIGSTOP)
    os.kill(server_pid, signal.SIGSTOP)
    time.sleep(freeze_s)
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGCONT)  # the loop first: it finds the board's latched fault
    os.kill(server_pid, signal.SIGCONT)
    setup = {
        "mode_before": before["mode"],
        "fault_before": before["fault"],
        "reset_status": reset.status_code,
        "reset_answer": reset.json(),
        "moves_accepted": [r.status_code, second.status_code],
        "frozen_in_mode": frozen_in,
    }
    try:
        match = emulator.wait_for(HORIZON_LINE, 5.0)
    except AssertionError as exc:
        return {"frozen_ms": freeze_s * 1e3, "error": str(exc), **setup}
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:  # the loop back (a new one, if it was replaced)
        diag = http.get("/diagnostics").json()
        state = http.get("/state").json()
        if diag["loop_alive"] and state["mode"] == "fault" and diag["loop_lost"] is None:
            break
        if diag["loop_alive"] and diag["loop_pid"] != pid:
            time.sleep(0.2)
            state = http.get("/state").json()
            break
        time.sleep(0.05)
    return {
        "frozen_ms": freeze_s * 1e3,
        "zeroed_after_ms": int(match.group(2)),
        "horizon_ms": horizon_ms,
        "fault": state["fault"],
        **setup,
    }


AXIS_NAMES = ("x", "y", "z", "a3", "a4", "a5", "a6", "a7")
DIAGNOSTICS = (
    "lag_median_ms",
    "lag_p99_ms",
    "lag_p999_ms",
    "lag_max_ms",
    "overruns",
    "exchanges",
    "late_exchanges",
    "max_readings_per_exchange",
    "pulses_dropped",
    "loop_restarts",
    "realtime_text",
    "recorder_lost_samples",
)


def _horizon(diag: dict[str, Any]) -> dict[str, Any]:
    link = diag.get("link") or {}
    depths = {int(k): int(v) for k, v in (link.get("horizon_depths") or {}).items()}
    played = sum(depths.values())
    beyond = sum(v for k, v in depths.items() if k >= 3)
    return {
        "ticks_played": played,
        "ticks_beyond_3": beyond,
        "share_beyond_3": beyond / played if played else 0.0,
        "deepest": max(depths) if depths else 0,
        "depths": depths,
    }


def _run(
    realtime: bool,
    targets: dict[str, list[float]],
    clients: int,
    hogs: int,
    tmp: Path,
    stall: bool,
    horizon_ms: int | None = None,
) -> dict[str, Any]:
    """One console with an axis per emulator (a board each), the moves, the figures."""
    mode = "--realtime" if realtime else "--lockstep"
    procs: list[Process] = []
    hog_procs: list[subprocess.Popen[bytes]] = []
    stop = threading.Event()
    try:
        emulators = {}
        for axis in targets:
            emulators[axis] = Emulator(mode)
            procs.append(emulators[axis])
        data = tmp / ("rt" if realtime else "lock")
        config = tmp / f"console-{'rt' if realtime else 'lock'}.toml"
        horizon = f"horizon_ms = {horizon_ms}\n" if horizon_ms is not None else ""
        config.write_text(
            "".join(f'[axes.{a}]\nstage = "{e.tcp_url}"\n{horizon}' for a, e in emulators.items()),
            encoding="utf-8",
        )
        console = Console(data, "--no-viser", "--config", str(config))
        procs.append(console)
        base = console.host
        hog_procs = _hogs(hogs)
        thread, readers = _readers(base, clients, stop)
        with httpx.Client(base_url=f"http://{base}/api/v1", timeout=10.0) as http:
            take_lease(http)  # the bench commands as a script does, with the lease's token
            time.sleep(1.0)
            result = _moves(http, targets)
            diags = {a: http.get(f"/axes/{a}/diagnostics").json() for a in targets}
            for axis, diag in diags.items():
                result["per_axis"][axis]["diagnostics"] = {k: diag.get(k) for k in DIAGNOSTICS}
                result["per_axis"][axis]["horizon"] = _horizon(diag)
            first = next(iter(targets))
            result["diagnostics"] = result["per_axis"][first]["diagnostics"]
            result["horizon"] = result["per_axis"][first]["horizon"]
            stop.set()
            thread.join(5.0)
            result["ws_clients"] = clients
            result["ws_samples_lost"] = sum(r.get("lost", 0) for r in readers)
            if stall:
                result["stall"] = _stall(http, emulators[first], console.pid)
        return result
    finally:
        stop.set()
        for hog in hog_procs:
            hog.kill()
            hog.wait()
        for p in reversed(procs):
            p.stop()


def run_against(
    url: str, minutes: float, clients: int = 20, hogs: int = 2, token: str | None = None
) -> dict[str, Any]:
    """The same moves, clients and hogs against a console that runs already (the compose
    demo, say), on its first axis; no lockstep run and no stall (the bench owns neither
    process). The figures of its realtime run."""
    count = max(2, round(minutes * 60.0 / MOVE_PERIOD_S))
    rng = np.random.default_rng(7)
    base = url.rstrip("/").removeprefix("http://")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    stop = threading.Event()
    hog_procs = _hogs(hogs)
    try:
        with httpx.Client(base_url=f"http://{base}/api/v1", timeout=10.0, headers=headers) as http:
            axis = http.get("/axes").json()[0]["name"]
            targets = {axis: [float(v) for v in rng.uniform(20.0, 480.0, size=count)]}
            thread, readers = _readers(base, clients, stop)
            take_lease(http)
            result = _moves(http, targets)
            diag = http.get(f"/axes/{axis}/diagnostics").json()
            result["diagnostics"] = {k: diag.get(k) for k in DIAGNOSTICS}
            result["horizon"] = _horizon(diag)
            stop.set()
            thread.join(5.0)
            result["ws_clients"] = clients
            result["ws_samples_lost"] = sum(r.get("lost", 0) for r in readers)
            http.delete("/lease")
    finally:
        stop.set()
        for hog in hog_procs:
            hog.kill()
            hog.wait()
    return {"minutes": minutes, "hogs": hogs, "axes": [axis], "url": url, "realtime": result}


def run_bench(
    minutes: float,
    clients: int = 20,
    hogs: int | None = None,
    lockstep_moves: int | None = None,
    axes: int = 1,
    horizon_ms: int | None = None,
) -> dict[str, Any]:
    """horizon_ms: each board's command horizon (default: the link's)."""
    hogs = 2 if hogs is None else hogs
    count = max(2, round(minutes * 60.0 / MOVE_PERIOD_S))
    rng = np.random.default_rng(7)
    targets = {
        name: [float(v) for v in rng.uniform(20.0, 480.0, size=count)] for name in AXIS_NAMES[:axes]
    }
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        rt = _run(True, targets, clients, hogs, tmp, stall=True, horizon_ms=horizon_ms)
        n = lockstep_moves or count
        lock = _run(False, {a: t[:n] for a, t in targets.items()}, clients, hogs, tmp, stall=False)
    ratio = rt["settle_p50_s"] / lock["settle_p50_s"] if lock["settle_p50_s"] else float("nan")
    return {
        "minutes": minutes,
        "hogs": hogs,
        "axes": list(targets),
        "realtime": rt,
        "lockstep": lock,
        "settle_p50_ratio": ratio,
    }


def _or_dash(value: float | None, spec: str) -> str:
    """A figure, or "-" where there is none (a move refused or never answered has no target
    in its record: the table of a 10-minute run with one failed at the end)."""
    return "-" if value is None else format(value, spec)


def miss_line(axis: str, miss: dict[str, Any]) -> str:
    """One move that did not settle in time, as the table lists it."""
    why = f" ({miss['reason']})" if miss["reason"] else ""
    return (
        f"  not settled in 1.5 s, {axis}: sent at {_or_dash(miss['sent_s'], '.2f')} s, "
        f"the next {_or_dash(miss['had_s'], '.2f')} s later; "
        f"{_or_dash(miss['start_um'], '.3f')} -> {_or_dash(miss['target_um'], '.3f')} um, "
        f"{miss['status']}{why}, final error {_or_dash(miss['final_error_nm'], '.1f')} nm, "
        f"{_or_dash(miss['pulses'], 'd')} pulses"
    )


def format_table(r: dict[str, Any]) -> str:
    rt = r["realtime"]
    lock = r.get("lockstep")
    d = rt["diagnostics"]
    h = rt["horizon"]
    st = rt.get("stall", {})
    where = (
        f"the console at {r['url']}"
        if "url" in r
        else f"{len(r['axes'])} axis(es), each on an emulator --realtime over TCP"
    )
    lines = [
        f"{where}, {r['minutes']:g} min, a move every 1.5 s per axis, "
        f"{rt['ws_clients']} WebSocket clients, recorder on, {r['hogs']} CPU hogs:",
        f"  {'':<12} {'moves':>6} {'faults':>7} {'settled<=1.5s':>14} {'p50':>8} {'p95':>8}",
    ]
    for name, x in (("realtime", rt), ("lockstep", lock)):
        if x is None:
            continue
        lines.append(
            f"  {name:<12} {x['moves']:>6} {x['faults']:>7} {100 * x['settled_share']:>13.1f}% "
            f"{x['settle_p50_s']:>7.3f}s {x['settle_p95_s']:>7.3f}s"
        )
    if lock is not None:
        lines.append(f"  settle p50 realtime / lockstep: {r['settle_p50_ratio']:.3f}")
    lines += [
        f"  host lateness (loop process, {d['realtime_text']}): p50 {d['lag_median_ms']:.3f} ms, "
        f"p99 {d['lag_p99_ms']:.3f}, p99.9 {d['lag_p999_ms']:.3f}, max {d['lag_max_ms']:.1f} ms",
        f"  horizon: {h['ticks_beyond_3']} of {h['ticks_played']} ticks played from a prediction "
        f"over 3 ticks old ({100 * h['share_beyond_3']:.3f}%), deepest {h['deepest']} ticks; "
        f"{d['late_exchanges']} late exchanges, at most {d['max_readings_per_exchange']} "
        f"readings in one; {d['pulses_dropped']} pulses dropped",
        f"  the bench's own sending: each move at most {rt['sender_late_max_s']:.2f} s after "
        f"its slot (p99 {rt['sender_late_p99_s']:.2f} s), never sooner than 1.5 s after the "
        "last on its axis",
        f"  WebSocket samples lost: {rt['ws_samples_lost']}; recorder lost samples: "
        f"{d['recorder_lost_samples']}; loop restarts: {d['loop_restarts']}",
    ]
    if len(r["axes"]) > 1:
        for axis, x in rt["per_axis"].items():
            xd = x["diagnostics"]
            lines.append(
                f"  axis {axis}: {x['moves']} moves, {x['faults']} faults, "
                f"{100 * x['settled_share']:.1f}% settled <= 1.5 s, p50 {x['settle_p50_s']:.3f} s, "
                f"p95 {x['settle_p95_s']:.3f} s; lateness p99 {xd['lag_p99_ms']:.3f} ms, max "
                f"{xd['lag_max_ms']:.1f} ms; horizon deepest {x['horizon']['deepest']} ticks"
            )
    if rt["refusals"]:
        lines.append(f"  moves refused: {rt['refusals']}")
    if rt["fault_reasons"]:
        lines.append(f"  faults: {rt['fault_reasons']}")
    for axis, x in rt.get("per_axis", {"": rt}).items():
        lines += [miss_line(axis, miss) for miss in x.get("misses", [])]
    if st.get("error"):
        lines.append(f"  stall: NOT SHOWN: {st['error']}; set-up: {st}")
    elif st:
        lines.append(
            f"  stall: console frozen {st['frozen_ms']:.0f} ms mid-move: the board zeroed "
            f"its drives {st['zeroed_after_ms']} ms after the last plan came "
            "[issue: within the horizon + 1 tick]"
        )
        lines.append(f"  the console said: {st['fault']}")
    return "\n".join(lines)
