"""The README's pictures of the console: a real console with three simulated axes and its 3D
scene, a few moves made through the API, and the page in Debian's Chromium at 1920x1080,
1280x720 and 1024x768 (and one in dark mode), written to docs/.

    .venv/bin/python scripts/screenshots.py
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import httpx
from playwright.sync_api import sync_playwright

from backend.benchmarks.console import CHROMIUM, CHROMIUM_ARGS
from backend.benchmarks.harness import REPO, Console, take_lease

SIZES = [(1920, 1080), (1280, 720), (1024, 768)]
CONFIG = '[axes.x]\nstage = "sim"\n[axes.y]\nstage = "sim"\n[axes.z]\nstage = "sim"\n'
MOVES = {"x": [80.0, 120.0], "y": [300.0, 250.0], "z": [10.0, 40.000]}


def settle(http: httpx.Client, axis: str, target_um: float) -> None:
    r = http.post(f"/axes/{axis}/move", json={"target_um": target_um})
    r.raise_for_status()
    move = r.json()["move_id"]
    deadline = time.monotonic() + 15
    while http.get(f"/axes/{axis}/moves/{move}").json()["status"] not in (
        "settled",
        "failed",
        "stopped",
    ):
        assert time.monotonic() < deadline, f"{axis} never settled at {target_um}"
        time.sleep(0.05)


def main() -> None:
    out = REPO / "docs"
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "console.toml"
        config.write_text(CONFIG, encoding="utf-8")
        console = Console(Path(tmp) / "data", "--config", str(config))
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1920, "height": 1080})
                page.goto(console.url)
                page.wait_for_function(
                    "() => document.querySelector('[data-testid=connection-status]')"
                    ".dataset.state === 'live'"
                )
                with httpx.Client(base_url=f"{console.base_url}/api/v1", timeout=10) as http:
                    http.headers["X-Client-Id"] = "screenshots"
                    take_lease(http)
                    for i in range(2):
                        for axis, targets in MOVES.items():
                            settle(http, axis, targets[i])
                    http.delete("/lease")
                page.wait_for_timeout(2500)  # the scene and the moves table catch up
                for width, height in SIZES:
                    page.set_viewport_size({"width": width, "height": height})
                    page.wait_for_timeout(800)
                    page.screenshot(path=out / f"console-{width}x{height}.png")
                    print(f"docs/console-{width}x{height}.png")
                page.emulate_media(color_scheme="dark")
                page.set_viewport_size({"width": 1280, "height": 720})
                page.wait_for_timeout(800)
                page.screenshot(path=out / "console-dark-1280x720.png")
                print("docs/console-dark-1280x720.png")
                browser.close()
        finally:
            console.terminate()


if __name__ == "__main__":
    main()
