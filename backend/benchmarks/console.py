"""`piezo-console bench console`: the browser console's live plots under real telemetry.

A real `piezo-console serve` subprocess and Debian's Chromium (headless, through Playwright): the
page is loaded, the stage moves back and forth between two targets for the whole run, and the page
itself counts its plot redraws (window.consoleStats). Memory is the JavaScript heap after a forced
garbage collection at the start, half-way and at the end: a page that keeps what it has drawn
grows in the second half as in the first; warm-up (compiled code, caches) does not. A residual
growth of a few kB/s is Chromium's DevTools keeping a record of every request while Playwright is
attached (a heap snapshot diff shows blink::NetworkResourcesData growing by one entry per GET of
the page's 200 ms status poll, and no object of the page's own growing); a browser without
DevTools attached does not keep them.

Playwright is a development dependency (`pip install -e '.[dev]'`); Chromium comes from
`apt-get install -y chromium`, never from `playwright install`.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from backend.benchmarks.harness import Console, take_lease

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TARGETS_UM = (50.0, 250.0)


def run_bench(seconds: float = 30.0, scene: bool = True, warmup_s: float = 3.0) -> dict[str, Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:  # pragma: no cover - a runtime-only install
        raise RuntimeError("bench console needs playwright: pip install -e '.[dev]'") from exc
    if not Path(CHROMIUM).is_file():
        raise RuntimeError(f"{CHROMIUM} is missing: apt-get install -y chromium")
    with tempfile.TemporaryDirectory(prefix="bench-console-") as tmp:
        console = Console(Path(tmp), *([] if scene else ["--no-viser"]))
        base = console.base_url
        try:
            with sync_playwright() as p, httpx.Client(base_url=base, timeout=10.0) as http:
                http.headers["X-Client-Id"] = "bench-console"
                take_lease(http, "/api/v1")  # the bench moves the stage as a script does
                browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                cdp = page.context.new_cdp_session(page)
                cdp.send("HeapProfiler.enable")
                page.goto(base + "/")
                page.wait_for_function("() => window.consoleStats && consoleStats.frames > 0")

                def heap_mb() -> float:
                    cdp.send("HeapProfiler.collectGarbage")
                    used = cdp.send("Runtime.getHeapUsage")["usedSize"]
                    return float(used) / 1e6

                def moving(until: float) -> int:
                    moves = 0
                    while time.monotonic() < until:
                        target = TARGETS_UM[moves % 2]
                        http.post("/api/v1/move", json={"target_um": target}).raise_for_status()
                        moves += 1
                        page.wait_for_timeout(1500)
                    return moves

                moving(time.monotonic() + warmup_s)
                heap_start = heap_mb()
                frames0 = page.evaluate("() => consoleStats.frames")
                draw0 = page.evaluate("() => consoleStats.drawMs")
                t0 = time.monotonic()
                moves = moving(t0 + seconds / 2)
                heap_mid = heap_mb()
                moves += moving(t0 + seconds)
                elapsed = time.monotonic() - t0
                frames = page.evaluate("() => consoleStats.frames") - frames0
                draw_ms = page.evaluate("() => consoleStats.drawMs") - draw0
                heap_end = heap_mb()
                browser.close()
        finally:
            console.terminate()
    return {
        "scene": scene,
        "seconds": round(elapsed, 2),
        "moves": moves,
        "plot_fps": round(frames / elapsed, 2),
        "draw_ms_mean": round(draw_ms / max(frames, 1), 3),
        "heap_start_mb": round(heap_start, 3),
        "heap_mid_mb": round(heap_mid, 3),
        "heap_end_mb": round(heap_end, 3),
        "heap_growth_mb": round(heap_end - heap_start, 3),
        "heap_growth_second_half_mb": round(heap_end - heap_mid, 3),
    }


def format_table(r: dict[str, Any]) -> str:
    return "\n".join(
        [
            f"browser console, {r['seconds']} s, {r['moves']} moves between "
            f"{TARGETS_UM[0]:g} and {TARGETS_UM[1]:g} um, 3D scene {'on' if r['scene'] else 'off'}",
            f"  plot redraws        {r['plot_fps']:8.2f} frames/s   (target >= 20)",
            f"  draw time (mean)    {r['draw_ms_mean']:8.3f} ms per frame (4 plots)",
            f"  JS heap after GC    {r['heap_start_mb']:8.3f} MB -> {r['heap_mid_mb']:.3f} MB "
            f"(half-way) -> {r['heap_end_mb']:.3f} MB",
            f"  second half         {r['heap_growth_second_half_mb']:+8.3f} MB",
        ]
    )
