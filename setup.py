"""The wheel carries the browser console: building it (`pip wheel .`, `python -m build`) puts
the page, its script and styles and uPlot (from the npm registry, as locked in
frontend/package-lock.json) into the package as `backend/web/`, which the server serves. An
editable install has no copy: it serves frontend/ of the checkout (scripts/setup.sh fills
frontend/node_modules)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
FRONTEND = ROOT / "frontend"
UPLOT = Path("node_modules") / "uplot" / "dist"
PAGE_FILES = ("uPlot.iife.min.js", "uPlot.min.css")


def _fetch_uplot() -> None:
    """frontend/node_modules from the lock file: npm ci where npm is, else the image's fetcher
    (the standard library only, checking each tarball against the lock's sha512)."""
    if (FRONTEND / UPLOT).is_dir():
        return
    npm = shutil.which("npm")
    if npm:
        subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--silent"], cwd=FRONTEND, check=True)
    else:
        fetcher = ROOT / "docker" / "fetch_npm.py"
        lock = FRONTEND / "package-lock.json"
        subprocess.run(
            [sys.executable, str(fetcher), str(lock), str(FRONTEND / "node_modules")], check=True
        )


class BuildWithPage(build_py):
    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        _fetch_uplot()
        web = Path(self.build_lib) / "backend" / "web"
        if web.exists():
            shutil.rmtree(web)
        (web / "src").mkdir(parents=True)
        shutil.copy2(FRONTEND / "index.html", web / "index.html")
        for path in (FRONTEND / "src").iterdir():
            if path.is_file():
                shutil.copy2(path, web / "src" / path.name)
        (web / UPLOT).mkdir(parents=True)
        for name in PAGE_FILES:
            shutil.copy2(FRONTEND / UPLOT / name, web / UPLOT / name)


setup(cmdclass={"build_py": BuildWithPage})
