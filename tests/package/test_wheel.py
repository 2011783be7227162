"""The package as a user installs it: a wheel built from the checkout, installed into a fresh
venv, `piezo-console serve` started from a directory that is not the checkout. The page, its
script, styles and uPlot must come from the installed package, and the data must go to the
user's data directory, not to the directory the server was started in.

The fresh venv has no pip of its own and reaches the dependencies (numpy, fastapi, ...) through
a path file naming this venv's site-packages: a path file's own path files are not read, so the
checkout's editable install stays out of it, and nothing is fetched from a registry."""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, expect

from backend.benchmarks.harness import ADDRESS, REPO, Process, stopping
from tests.browser.conftest import PAGE_TIMEOUT_MS


def _run(*args: str, cwd: Path = REPO) -> str:
    done = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, f"{' '.join(args)}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bin/ of a fresh venv with the wheel of this checkout installed in it."""
    root = tmp_path_factory.mktemp("wheel")
    _run(
        sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
        "--wheel-dir", str(root / "dist"), str(REPO),
    )  # fmt: skip
    (wheel,) = (root / "dist").glob("piezo_vcm_console-*.whl")
    venv = root / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", str(venv))
    _run(
        sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install",
        "--quiet", "--no-deps", "--no-index", str(wheel),
    )  # fmt: skip
    site = Path(
        _run(
            str(venv / "bin" / "python"),
            "-c",
            "import sysconfig; print(sysconfig.get_path('purelib'))",
        ).strip()
    )
    (site / "_piezo_console_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    return venv / "bin"


def test_the_wheel_holds_the_page_and_its_library(installed: Path) -> None:
    where = _run(
        str(installed / "python"), "-c",
        "import backend, pathlib; print(pathlib.Path(backend.__file__).parent)",
        cwd=installed,
    ).strip()  # fmt: skip
    package = Path(where)
    assert installed.parent in package.parents, f"backend imported from {package}"
    web = package / "web"
    for name in ("index.html", "src/console.js", "src/console.css"):
        assert (web / name).is_file(), name
    uplot = web / "node_modules" / "uplot" / "dist"
    assert (uplot / "uPlot.iife.min.js").stat().st_size > 10_000


@pytest.fixture
def served(installed: Path, tmp_path: Path) -> Iterator[tuple[str, Path, Path]]:
    """The installed console, started in an empty directory with HOME in tmp_path: its URL,
    the directory it was started in and the user's home."""
    home, elsewhere = tmp_path / "home", tmp_path / "elsewhere"
    home.mkdir()
    elsewhere.mkdir()
    env = {
        "PATH": f"{installed}:/usr/bin:/bin",
        "HOME": str(home),
        "NUMBA_CACHE_DIR": str(tmp_path / "numba"),
    }
    with stopping(
        lambda: Process(
            [str(installed / "piezo-console"), "serve", "--no-viser", "--port", "0"],
            env=env,
            cwd=elsewhere,
        )
    ) as start:
        server = start()
        port = int(server.wait_for(ADDRESS, 120.0).group(1))
        yield f"http://127.0.0.1:{port}", elsewhere, home


def test_the_installed_console_serves_the_page_from_any_directory_and_keeps_data_in_the_users_dir(
    served: tuple[str, Path, Path], browser: Browser
) -> None:
    url, elsewhere, home = served
    health = json.load(urllib.request.urlopen(f"{url}/api/v1/health", timeout=10))
    data_dir = home / ".local" / "share" / "piezo-console"
    assert (health["status"], health["data_dir"]) == ("ok", str(data_dir)), health
    for asset in ("/static/console.js", "/static/console.css", "/vendor/uplot/uPlot.iife.min.js"):
        with urllib.request.urlopen(url + asset, timeout=10) as response:
            assert response.status == 200, asset
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    context.set_default_timeout(PAGE_TIMEOUT_MS)
    try:
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(url)
        expect(page.get_by_test_id("connection-status")).to_have_attribute("data-state", "live")
        page.get_by_test_id("target-input").fill("120")
        page.get_by_test_id("move-button").click()
        expect(page.get_by_test_id("mode-readout")).to_have_text("holding", timeout=15_000)
        position = float(page.get_by_test_id("position-readout").inner_text())
        assert abs(position - 120.0) <= 0.02
        # The live plots draw: uPlot's canvases are there and have been painted.
        painted = page.evaluate(
            """() => [...document.querySelectorAll('canvas')].filter((c) => {
                 const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                 for (let i = 3; i < d.length; i += 4) if (d[i] !== 0) return true;
                 return false; }).length"""
        )
        assert painted >= 4, f"{painted} plots drawn"
        page.screenshot(path=REPO / "artifacts" / "screenshots" / "wheel-console.png")
        assert not errors, errors
    finally:
        context.close()
    assert not any(elsewhere.iterdir()), (
        f"wrote into its start directory: {list(elsewhere.iterdir())}"
    )
    assert (data_dir / "audit.jsonl").is_file()
