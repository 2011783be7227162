"""The page's files: a broken install names what is missing and how to mend it (not a script
that a package user does not have)."""

from __future__ import annotations

import shutil
from pathlib import Path

from backend.api.app import FRONTEND_DIR, _page_missing


def test_the_page_served_is_whole() -> None:
    assert _page_missing(FRONTEND_DIR) is None


def test_a_broken_install_names_the_missing_file_and_how_to_mend_it(tmp_path: Path) -> None:
    web = tmp_path / "web"
    shutil.copytree(FRONTEND_DIR, web, ignore=shutil.ignore_patterns("*.map", "*.ts"))
    (web / "node_modules" / "uplot" / "dist" / "uPlot.iife.min.js").unlink()
    message = _page_missing(web)
    assert message is not None
    assert "uPlot.iife.min.js" in message and "pip wheel" in message
    assert "setup.sh" not in message
