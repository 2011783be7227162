"""`piezo-console bench device`: the device link's figures against the emulator process.

Round-trip latency of one EXCHANGE (median, 99th percentile, worst) paced at 1 kHz over loopback
TCP and over the emulator's pty pair (serial); then the whole control loop in lockstep on the
emulator over TCP for --seconds (default 60), holding a 200 um move: exchanges, missed
exchanges, retries, CRC errors and the loop's overruns.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from typing import Any

import numpy as np

from backend.hardware.device import DeviceStage
from backend.hardware.stage import TICK_S, DrivePlan
from backend.hardware.transport import transport_for
from backend.runtime.axis import Axis
from backend.runtime.commands import ServoConfig
from backend.runtime.worker import StageSpec

EMULATOR = (sys.executable, "-m", "backend.cli", "emulator", "--port", "0")
READY = re.compile(r"ready on (tcp://\S+) serial://(\S+)")


def _start_emulator() -> tuple[subprocess.Popen[str], str, str]:
    proc = subprocess.Popen(
        [*EMULATOR, "--lockstep", "--serial", "--watchdog-ms", "1000"],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    match = READY.search(line)
    if match is None:
        proc.kill()
        raise RuntimeError(f"the emulator did not start: {line!r}")
    return proc, match.group(1), f"serial://{match.group(2)}"


def _figures(rtts_s: np.ndarray) -> dict[str, float]:
    ms = rtts_s * 1e3
    return {
        "rtt_median_ms": float(np.median(ms)),
        "rtt_p99_ms": float(np.percentile(ms, 99)),
        "rtt_max_ms": float(ms.max()),
    }


def _latency(url: str, seconds: float) -> dict[str, Any]:
    """EXCHANGEs paced at 1 kHz on absolute deadlines, as the control loop sends them."""
    stage = DeviceStage(transport_for(url))
    plan = DrivePlan()
    try:
        n = round(seconds / TICK_S)
        t0 = time.perf_counter()
        for k in range(n):
            due = t0 + k * TICK_S
            now = time.perf_counter()
            if now < due:
                time.sleep(due - now)
            stage.send(plan)
            stage.advance()
        wall = time.perf_counter() - t0
        stats = stage.link_stats()
        return {
            "url": url,
            "exchanges": n,
            "rate_hz": n / wall,
            **_figures(stage.rtt_recent_s()[1:]),
            "missed": stats["missed"],
            "retries": stats["retries"],
            "crc_errors": stats["crc_errors"],
        }
    finally:
        stage.close()


def _sustain(url: str, seconds: float) -> dict[str, Any]:
    """The control loop in lockstep on the emulator: a move to 200 um, then holding."""
    axis = Axis("x", StageSpec(url=url), ServoConfig(-5e-6, 485e-6), (-10e-6, 490e-6))
    try:
        axis.start()
        start_s = axis.state().time_s
        record = axis.move(200e-6, "bench")
        t0 = time.perf_counter()
        time.sleep(seconds)
        wall = time.perf_counter() - t0
        time.sleep(2 * 0.5)  # the loop's link counters come every 0.5 s
        snap = axis.state()
        stats = axis.link or {}
        lags = axis.shared.lags()
    finally:
        axis.close()
    replies = int(stats.get("replies", 0))
    return {
        "url": url,
        "wall_s": wall,
        "stage_time_s": snap.time_s - start_s,
        "exchanges": replies,
        "rate_hz": replies / wall,
        "missed": stats.get("missed"),
        "retries": stats.get("retries"),
        "crc_errors": stats.get("crc_errors"),
        "links_lost": stats.get("links_lost"),
        "loop_overruns": snap.overruns,
        "loop_lag_p99_ms": float(np.percentile(lags, 99)) * 1e3 if lags.size else 0.0,
        "rtt_median_ms": stats.get("rtt_median_ms"),
        "rtt_p99_ms": stats.get("rtt_p99_ms"),
        "rtt_max_ms": stats.get("rtt_max_ms"),
        "move": record.status,
        "final_mode": str(snap.mode),
        "final_error_nm": (snap.target_m - snap.position_m) * 1e9,
        "fault": snap.fault,
    }


def run_bench(seconds: float = 60.0, latency_seconds: float = 5.0) -> dict[str, Any]:
    proc, tcp_url, serial_url = _start_emulator()
    try:
        return {
            "latency": {
                "tcp": _latency(tcp_url, latency_seconds),
                "serial": _latency(serial_url, latency_seconds),
            },
            "lockstep": _sustain(tcp_url, seconds),
        }
    finally:
        proc.terminate()
        proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()


def format_table(result: dict[str, Any]) -> str:
    lines = ["device link against the emulator (lockstep), EXCHANGE round trips paced at 1 kHz"]
    for name, r in result["latency"].items():
        lines.append(
            f"  {name:<6} {r['url']:<28} median {r['rtt_median_ms']:.3f} ms, "
            f"p99 {r['rtt_p99_ms']:.3f} ms, max {r['rtt_max_ms']:.2f} ms over "
            f"{r['exchanges']} exchanges at {r['rate_hz']:.0f} Hz; missed {r['missed']}"
        )
    s = result["lockstep"]
    lines += [
        f"control loop in lockstep over TCP for {s['wall_s']:.0f} s (move to 200 um, then hold):",
        f"  {s['exchanges']} exchanges ({s['rate_hz']:.1f} per s), stage time "
        f"{s['stage_time_s']:.3f} s; missed {s['missed']}, retries {s['retries']}, "
        f"CRC errors {s['crc_errors']}, links lost {s['links_lost']}  [issue: no missed exchange]",
        f"  round trip median {s['rtt_median_ms']:.3f} ms, p99 {s['rtt_p99_ms']:.3f} ms, "
        f"max {s['rtt_max_ms']:.2f} ms; loop overruns {s['loop_overruns']}, "
        f"lag p99 {s['loop_lag_p99_ms']:.2f} ms",
        f"  move {s['move']}, ending {s['final_mode']} at {s['final_error_nm']:.1f} nm"
        + (f" (fault: {s['fault']})" if s["fault"] else ""),
    ]
    return "\n".join(lines)
