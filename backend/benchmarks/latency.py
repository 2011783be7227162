"""`piezo-console latency`: how late this host wakes a 1 kHz loop, in the manner of LinuxCNC's
latency test, and whether it can drive a controller board on its own clock.

A process of its own runs a loop on absolute 1 ms deadlines (the control loop's way: sleep to
the deadline, measure how late it woke) for half the time at normal priority and, where the OS
permits, half at SCHED_FIFO with memory locked, as the console's loop process asks for. The
lateness a board must ride out is the worst one seen; the console sends it that much and more of
planned commands (the horizon, `serve --horizon-ms`).
"""

from __future__ import annotations

import math
import multiprocessing as mp
from typing import Any

import numpy as np

from backend.hardware import rtsched
from backend.hardware.stage import MAX_HORIZON_TICKS, TICK_S
from backend.hardware.transport import SERIAL_HORIZON_TICKS

HORIZON_MARGIN = 2.0  # the horizon covers twice the worst lateness seen
MIN_HORIZON_MS = 20
DEFAULT_HORIZON_MS = SERIAL_HORIZON_TICKS  # the shorter of the links' defaults (1 ms ticks)


def _measure(seconds: float, realtime: bool, out: Any) -> None:
    """In a child process: the lateness of each wake-up, in ms, over `seconds`."""
    import time

    got = rtsched.make_realtime(rtsched.DEFAULT_PRIORITY if realtime else None)
    n = max(1, round(seconds / TICK_S))
    lags = np.zeros(n)
    perf, sleep = time.perf_counter, time.sleep
    t0 = perf()
    for k in range(n):
        due = t0 + k * TICK_S
        now = perf()
        if now < due:
            sleep(due - now)
            now = perf()
        lags[k] = now - due
    out.send((got.as_dict(), got.describe(), lags * 1e3))


def _run(seconds: float, realtime: bool) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    rx, tx = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_measure, args=(seconds, realtime, tx), daemon=True)
    proc.start()
    tx.close()
    got, text, lags_ms = rx.recv()
    proc.join(10.0)
    p50, p99, p999, worst = (float(v) for v in np.percentile(lags_ms, [50, 99, 99.9, 100]))
    return {
        "asked_realtime": realtime,
        "scheduling": got,
        "scheduling_text": text,
        "ticks": int(lags_ms.size),
        "late_p50_ms": p50,
        "late_p99_ms": p99,
        "late_p999_ms": p999,
        "late_max_ms": worst,
        "ticks_over_1ms": int(np.sum(lags_ms > 1.0)),
    }


def verdict(worst_ms: float) -> dict[str, Any]:
    """Whether a board on its own clock can be driven from here, and with which horizon."""
    horizon = max(MIN_HORIZON_MS, math.ceil(HORIZON_MARGIN * worst_ms / 10.0) * 10)
    ok = horizon <= MAX_HORIZON_TICKS * TICK_S * 1e3
    if ok:
        flag = (
            "" if horizon <= DEFAULT_HORIZON_MS else f" (start serve with --horizon-ms {horizon})"
        )
        text = (
            f"this host can drive a board on its own clock: the worst wake-up was "
            f"{worst_ms:.1f} ms late; a horizon of {horizon} ms covers it twice over{flag}; "
            "the loop's watchdog judges it hung only once that plan would have run out"
        )
    else:
        text = (
            f"this host cannot drive a board on its own clock: it woke {worst_ms:.0f} ms late, "
            f"beyond the longest horizon a board takes ({MAX_HORIZON_TICKS} ms); use a lockstep "
            "board, or an idle or real-time host"
        )
    return {"can_drive_realtime_board": ok, "horizon_ms": horizon if ok else None, "text": text}


def run_latency(seconds: float) -> dict[str, Any]:
    normal = _run(seconds / 2.0, realtime=False)
    fifo = _run(seconds / 2.0, realtime=True)
    best = fifo if fifo["scheduling"]["policy"] == "SCHED_FIFO" else normal
    return {
        "seconds": seconds,
        "normal": normal,
        "realtime": fifo,
        "loop_gets": best["scheduling_text"],
        "verdict": verdict(best["late_max_ms"]),
    }


def format_table(result: dict[str, Any]) -> str:
    lines = [
        f"1 kHz wake-ups on this host, {result['seconds'] / 2:g} s each "
        "(lateness behind each absolute deadline):",
        f"  {'':<38} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8}   late > 1 ms",
    ]
    for key, label in (("normal", "normal priority"), ("realtime", "as the control loop runs")):
        r = result[key]
        name = f"{label}: {r['scheduling']['policy']}"
        lines.append(
            f"  {name:<38} {r['late_p50_ms']:7.3f}  {r['late_p99_ms']:7.3f}  "
            f"{r['late_p999_ms']:7.3f}  {r['late_max_ms']:7.2f}   {r['ticks_over_1ms']} of "
            f"{r['ticks']} (ms)"
        )
    lines.append(f"the control loop gets: {result['loop_gets']}")
    lines.append(result["verdict"]["text"])
    return "\n".join(lines)
