"""Real-browser tests of the operator console: a real `piezo-console serve` subprocess and Debian's
Chromium driven by Playwright (sync API).

Every test gets a fresh server (about a second to start; a fresh stage at 0 um, idle, with no
control lease held) and a fresh browser context (its own profile, so its own console id). The
browser process itself is shared by the session. Chromium is Debian's /usr/bin/chromium: never
`playwright install`.

Screenshots of the states the tests reach go to artifacts/screenshots/ (gitignored).
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Browser, ConsoleMessage, Error, Page

from backend.benchmarks.harness import REPO, ProcessExited, stopping
from backend.benchmarks.harness import Console as HarnessConsole

SCREENSHOTS = REPO / "artifacts" / "screenshots"
PAGE_TIMEOUT_MS = 15_000


class Server(HarnessConsole):
    """One `piezo-console serve` process on 127.0.0.1 (backend.benchmarks.harness)."""

    def __init__(
        self, data_dir: Path, port: int = 0, viser: bool = False, extra: tuple[str, ...] = ()
    ) -> None:
        super().__init__(data_dir, *([] if viser else ["--no-viser"]), *extra, port=port)


ServerExitedError = ProcessExited  # the server ended before it listened (e.g. port taken)


@pytest.fixture
def start_server(tmp_path: Path) -> Iterator[Callable[..., Server]]:
    """Start servers (fresh data dirs under tmp_path); every one is SIGTERMed at teardown."""
    numbers = itertools.count()

    def make(port: int = 0, viser: bool = False, extra: tuple[str, ...] = ()) -> Server:
        return Server(tmp_path / f"data-{next(numbers)}", port, viser, extra)

    with stopping(make) as start:
        yield start


@pytest.fixture
def server(start_server: Callable[..., Server]) -> Server:
    """A fresh console server of this test's own: stage at 0 um, idle, no lease held."""
    return start_server()


@pytest.fixture(scope="session")
def screenshots() -> Path:
    """artifacts/screenshots/, emptied of this suite's old pictures at the start of the session."""
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    for old in SCREENSHOTS.glob("browser-*.png"):
        old.unlink()
    return SCREENSHOTS


class Console:
    """The page as an operator sees it: the readouts by data-testid, waits on what they show."""

    def __init__(self, page: Page, server: Server, screenshots: Path, test_name: str) -> None:
        self.page = page
        self.server = server
        self._screenshots = screenshots
        self._test_name = test_name
        self.page_errors: list[str] = []
        self.console_errors: list[str] = []
        page.on("pageerror", lambda exc: self.page_errors.append(str(exc)))
        page.on("console", self._on_console)

    def _on_console(self, message: ConsoleMessage) -> None:
        if message.type == "error":
            self.console_errors.append(message.text)

    def testid(self, name: str) -> Any:
        return self.page.get_by_test_id(name)

    def text(self, name: str) -> str:
        return str(self.testid(name).inner_text()).strip()

    def number(self, name: str) -> float:
        text = self.text(name)
        try:
            return float(text)
        except ValueError:
            raise AssertionError(f"{name} shows {text!r}, not a number") from None

    def snapshot(self) -> dict[str, str]:
        """Every readout at one moment (read in one go in the page; of the first axis card)."""
        values: dict[str, str] = self.page.evaluate(
            """() => Object.fromEntries(
                 [...document.querySelectorAll('[data-testid]')]
                   .filter((e) => e.tagName === 'SPAN' || e.tagName === 'DIV')
                   .reverse()
                   .map((e) => [e.dataset.testid,
                                e.dataset.testid === 'connection-status'
                                  ? (e.dataset.state || '') : e.textContent.trim()]))"""
        )
        return values

    def wait_for(
        self, js_predicate: str, what: str, timeout_s: float = 15.0, arg: Any = None
    ) -> None:
        """Wait until js_predicate(r, arg) is true, r(testid) being that element's text; on a
        timeout fail naming what was awaited and what the page showed."""
        script = (
            "(arg) => { const r = (id) => { const e = document.querySelector("
            '`[data-testid="${id}"]`); return e ? e.textContent.trim() : null; };'
            f" return ({js_predicate})(r, arg); }}"
        )
        try:
            self.page.wait_for_function(script, arg=arg, timeout=timeout_s * 1000, polling=50)
        except Error as exc:
            if "Timeout" not in str(exc):
                raise
            self.screenshot(f"timeout-{re.sub(r'[^a-z0-9]+', '-', what.lower())[:40]}")
            raise AssertionError(
                f"the page did not show {what} within {timeout_s} s; it shows {self.snapshot()}"
            ) from None

    def wait_mode(self, *modes: str, timeout_s: float = 15.0) -> str:
        self.wait_for(
            "(r, modes) => modes.includes(r('mode-readout'))",
            f"mode {' or '.join(modes)}",
            timeout_s,
            list(modes),
        )
        return self.text("mode-readout")

    def wait_position(self, um: float, tol_um: float, timeout_s: float = 15.0) -> float:
        self.wait_for(
            "(r, [v, tol]) => Math.abs(parseFloat(r('position-readout')) - v) <= tol",
            f"position {um} +/- {tol_um} um",
            timeout_s,
            [um, tol_um],
        )
        return self.number("position-readout")

    def wait_connection(self, state: str, timeout_s: float = 15.0) -> None:
        self.page.wait_for_function(
            "(s) => document.querySelector('[data-testid=\"connection-status\"]')"
            ".dataset.state === s",
            arg=state,
            timeout=timeout_s * 1000,
            polling=50,
        )

    def wait_live(self) -> None:
        """Connected, and the readouts show telemetry (a mode and a numeric position)."""
        self.wait_connection("live")
        self.wait_for(
            "(r) => r('mode-readout') !== '-' && !isNaN(parseFloat(r('position-readout')))",
            "telemetry in the readouts",
        )

    def wait_rest(self, timeout_s: float = 15.0) -> float:
        """Wait for 'holding' and return the position it holds."""
        self.wait_mode("holding", timeout_s=timeout_s)
        return self.number("position-readout")

    def move_to(self, target: str) -> None:
        self.testid("target-input").fill(target)
        self.testid("move-button").click()

    def screenshot(self, state: str) -> Path:
        path = self._screenshots / f"browser-{self._test_name}-{state}.png"
        self.page.screenshot(path=path, full_page=True)
        return path


@pytest.fixture
def console(
    browser: Browser, server: Server, screenshots: Path, request: pytest.FixtureRequest
) -> Iterator[Console]:
    """A fresh browser context (own profile and console id) with the console page loaded and
    live. At teardown: no uncaught script error in the page, and everything closed."""
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    context.set_default_timeout(PAGE_TIMEOUT_MS)
    try:
        page = context.new_page()
        name = re.sub(r"[^a-zA-Z0-9]+", "-", request.node.name.removeprefix("test_")).strip("-")
        c = Console(page, server, screenshots, name)
        page.goto(server.url)
        yield c
        if not c.page_errors:
            c.screenshot("end")
        assert not c.page_errors, f"uncaught script errors in the page: {c.page_errors}"
    finally:
        context.close()
