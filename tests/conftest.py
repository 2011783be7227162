"""Fixtures shared by several suites: one Playwright driver and one Chromium for the whole session
(tests/browser, tests/package: two sync drivers cannot run at once), and one real PostgreSQL
server (tests/runtime, tests/api), started when a test first asks for it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Playwright, sync_playwright

from backend.benchmarks.console import CHROMIUM, CHROMIUM_ARGS
from tests.postgres import fresh_database, postgres_server

REPORTS = pytest.StashKey[dict[str, pytest.TestReport]]()

# The files that take longest, longest first: the parallel suite (pytest-xdist, a file per
# worker at a time) starts them first, so that no long file starts last and runs on alone.
LONGEST_FIRST = (
    "tests/api/test_schemathesis.py",
    "tests/backend/test_cli.py",
    "tests/api/test_commission.py",
    "tests/browser/test_instrument.py",
    "tests/browser/test_console_page.py",
    "tests/control/test_commissioning.py",
    "tests/browser/test_commission_page.py",
    "tests/ioc/test_ioc.py",
    "tests/sim/test_integrator.py",
    "tests/api/test_axes.py",
    "tests/device/test_console.py",
    "tests/api/test_profile.py",
)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """Each phase's report on the test item (item.stash[REPORTS]), for fixtures that show the
    logs of the processes a failed test ran against."""
    report = yield
    item.stash.setdefault(REPORTS, {})[report.when] = report
    return report


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {path: k for k, path in enumerate(LONGEST_FIRST)}
    root = Path(__file__).resolve().parents[1]

    def key(item: pytest.Item) -> int:
        return rank.get(item.path.relative_to(root).as_posix(), len(rank))

    items.sort(key=key)  # stable: within a file, and among the rest, the order stays


@pytest.fixture(scope="session")
def playwright_driver() -> Iterator[Playwright]:
    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="session")
def browser(playwright_driver: Playwright) -> Iterator[Browser]:
    if not Path(CHROMIUM).is_file():
        pytest.fail(
            f"{CHROMIUM} is missing: apt-get install -y chromium (never playwright install)"
        )
    b = playwright_driver.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    yield b
    b.close()


@pytest.fixture(scope="session")
def postgres() -> Iterator[str]:
    with postgres_server() as url:
        yield url


@pytest.fixture
def postgres_db(postgres: str, request: pytest.FixtureRequest) -> str:
    """An empty database of its own for each test."""
    name = "t_" + "".join(c if c.isalnum() else "_" for c in request.node.name)[:50].lower()
    return fresh_database(postgres, name)
