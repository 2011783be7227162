"""The page as an operator's instrument, in a real Chromium against a real console: the layout
at the three screen sizes for one to three axes, state that cannot be missed (the banner),
the keyboard from anywhere, the control lease between two browsers, settings with the server's
refusals, the moves table, recorded runs opened and downloaded, diagnostics and the audit log,
dark mode, and the API docs with no internet."""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Locator, Page, Route, expect

from tests.browser.conftest import Console, Server
from tests.browser.test_console_page import POSITION_TOL_UM, STILL_TOL_UM, move_and_hold

SIZES = [(1920, 1080), (1280, 720), (1024, 768)]
AXES3 = """
[axes.x]
stage = "sim"
[axes.y]
stage = "sim"
[axes.z]
stage = "sim"
"""


@pytest.fixture
def three_axes(start_server: Callable[..., Server], tmp_path: Path) -> Server:
    config = tmp_path / "console.toml"
    config.write_text(AXES3, encoding="utf-8")
    return start_server(extra=("--config", str(config)))


def open_console(
    browser: Browser, server: Server, screenshots: Path, name: str, **context: object
) -> Console:
    ctx = browser.new_context(**{"viewport": {"width": 1400, "height": 1000}, **context})
    ctx.set_default_timeout(15_000)
    c = Console(ctx.new_page(), server, screenshots, name)
    c.page.goto(server.url)
    c.wait_live()
    return c


@pytest.fixture
def consoles(browser: Browser, screenshots: Path) -> Iterator[Callable[..., Console]]:
    """Open pages in browser contexts of their own; each checked for script errors and closed."""
    opened: list[Console] = []

    def make(server: Server, name: str, **context: object) -> Console:
        c = open_console(browser, server, screenshots, name, **context)
        opened.append(c)
        return c

    yield make
    try:
        for c in opened:
            assert not c.page_errors, f"uncaught script errors in {c._test_name}: {c.page_errors}"
    finally:
        for c in opened:
            c.page.context.close()


def card(console: Console, axis: str) -> Locator:
    return console.page.locator(f'[data-testid="axis-card"][data-axis="{axis}"]')


def move_card(console: Console, axis: str, target_um: float) -> None:
    """Move one axis from its card and wait until it holds there."""
    box = card(console, axis)
    box.get_by_test_id("target-input").fill(f"{target_um}")
    box.get_by_test_id("move-button").click()
    expect(box.get_by_test_id("mode-readout")).to_have_text("holding", timeout=15_000)
    position = float(box.get_by_test_id("position-readout").inner_text())
    assert abs(position - target_um) <= POSITION_TOL_UM + 1e-9, (axis, position)  # 10 nm: one step


def layout(page: Page) -> dict[str, object]:
    """What a user would see go wrong: the page wider than the window, plots wider than their
    panel, plots too short to carry three y ticks, a scene frame wider than its panel."""
    return page.evaluate(
        """() => {
          const doc = document.documentElement;
          const plots = [...document.querySelectorAll('.plots .plot')].map((el) => {
            const canvas = el.querySelector('canvas');
            const panel = el.closest('.panel').getBoundingClientRect();
            const box = canvas ? canvas.getBoundingClientRect() : {left: 0, right: 0, height: 0};
            return {id: el.id, ticks: Number(el.dataset.yTicks || 0), inside:
              box.left >= panel.left - 1 && box.right <= panel.right + 1, height: box.height};
          });
          const cards = [...document.querySelectorAll('[data-testid="axis-card"]')].map((c) => {
            const r = c.getBoundingClientRect();
            return {axis: c.dataset.axis, right: r.right, width: r.width};
          });
          return {scrollWidth: doc.scrollWidth, clientWidth: doc.clientWidth, plots, cards};
        }"""
    )


# --- 1: layout -----------------------------------------------------------------------------
@pytest.mark.parametrize("axes", [1, 3])
def test_the_layout_fits_each_screen_with_readable_plots(
    axes: int, request: pytest.FixtureRequest, consoles: Callable[..., Console]
) -> None:
    # The console this case needs, only that one (a 3-axis console is three loop processes).
    target: Server = request.getfixturevalue("server" if axes == 1 else "three_axes")
    c = consoles(target, f"layout-{axes}-axes")
    expect(c.page.get_by_test_id("axis-card")).to_have_count(axes)
    names = c.page.eval_on_selector_all(
        '[data-testid="axis-card"]', "(cs) => cs.map((c) => c.dataset.axis)"
    )
    assert names == ["x", "y", "z"][:axes]  # the console's order
    move_card(c, "x", 120.0)  # the position plot spans a range: its ticks are the hard case
    for width, height in SIZES:
        c.page.set_viewport_size({"width": width, "height": height})
        c.page.wait_for_function(
            "() => [...document.querySelectorAll('.plots .plot')].every((el) =>"
            " el.querySelector('canvas').getBoundingClientRect().right <="
            " el.closest('.panel').getBoundingClientRect().right + 1)",
            timeout=5_000,
        )
        c.page.wait_for_timeout(300)  # a few redraws at the new size
        seen = layout(c.page)
        assert seen["scrollWidth"] <= seen["clientWidth"], (width, seen)
        for plot in seen["plots"]:  # type: ignore[union-attr]
            assert plot["inside"], (width, plot)
            assert plot["ticks"] >= 3, (width, plot)
        for box in seen["cards"]:  # type: ignore[union-attr]
            assert box["right"] <= width, (width, box)
        c.screenshot(f"{width}x{height}")


# --- 2: state you cannot miss ----------------------------------------------------------------
def test_a_fault_shows_a_banner_with_its_cause_and_reset_clears_it(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "fault-banner")
    move_and_hold(c, 80.0)
    banner = c.testid("fault-banner")
    expect(banner).to_be_hidden()
    expect(c.testid("fault-readout")).to_have_text("none")
    expect(c.testid("fault-readout")).to_have_attribute("data-fault", "0")
    with httpx.Client(base_url=server.base_url, headers={"X-Client-Id": "test"}) as http:
        taken = http.post("/api/v1/lease/takeover")
        taken.raise_for_status()
        http.headers["X-Lease-Token"] = taken.json()["lease_token"]
        http.post("/api/v1/sim/faults", json={"fault": "sensor_out_of_range"}).raise_for_status()
        expect(banner).to_be_visible()
        expect(banner).to_have_attribute("data-kind", "fault")
        expect(c.testid("banner-cause")).to_contain_text("sensor")
        expect(c.testid("banner-reset")).to_be_visible()
        c.wait_mode("fault")
        expect(c.testid("fault-readout")).to_have_attribute("data-fault", "1")
        # No error against the target the fault left behind.
        expect(c.testid("error-readout")).to_have_text("-")
        expect(c.testid("target-readout")).to_have_text("-")
        c.screenshot("fault")
        http.delete("/api/v1/sim/faults").raise_for_status()
        http.delete("/api/v1/lease").raise_for_status()
    c.testid("banner-reset").click()
    expect(banner).to_be_hidden()
    c.wait_mode("idle", "holding")
    expect(c.testid("fault-readout")).to_have_text("none")
    expect(c.testid("fault-readout")).to_have_attribute("data-fault", "0")


def test_readouts_show_units_and_no_negative_zero(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "readouts")
    c.wait_mode("idle")
    first = c.page.locator('[data-testid="axis-card"]').first
    assert "µm" in first.inner_text() and "um" not in first.inner_text().replace("µm", "")
    for _ in range(10):
        values = c.snapshot()
        for key in ("position-readout", "vcm-readout", "pzt-readout", "error-readout"):
            # A negative zero ("-0", "-0.000"); a reading one count below 0 (-0.010 um at rest
            # at 0 um, the sensor's noise) is a true value, not one.
            assert re.fullmatch(r"-0(\.0*)?", values[key]) is None, (key, values[key])
        c.page.wait_for_timeout(50)


# --- 3: keyboard --------------------------------------------------------------------------------
def test_escape_in_a_focused_input_stops_a_continuous_jog(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "escape-from-input")
    move_and_hold(c, 50.0)
    c.testid("jog-step").select_option("10")  # 100 um/s held
    c.page.locator("body").click(position={"x": 5, "y": 5})
    c.page.keyboard.down("ArrowRight")
    c.wait_mode("jogging", timeout_s=5.0)
    c.testid("target-input").focus()  # the operator went to type a target: the jog goes on
    c.page.wait_for_timeout(200)
    assert c.text("mode-readout") == "jogging"
    c.page.keyboard.press("Escape")
    c.wait_mode("holding", timeout_s=10.0)
    c.page.keyboard.up("ArrowRight")
    rest = c.number("position-readout")
    c.page.wait_for_timeout(600)  # what a renewal would restart: nothing
    assert c.text("mode-readout") == "holding"
    assert abs(c.number("position-readout") - rest) <= STILL_TOL_UM


def test_shift_escape_is_the_estop_and_the_banner_resets_it(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "estop-key")
    move_and_hold(c, 60.0)
    c.testid("target-input").fill("200")  # typing, not yet sent
    c.testid("target-input").focus()
    c.page.keyboard.press("Shift+Escape")
    c.wait_mode("estop", timeout_s=5.0)
    banner = c.testid("fault-banner")
    expect(banner).to_have_attribute("data-kind", "estop")
    expect(c.testid("banner-title")).to_have_text("E-STOP")
    expect(c.testid("banner-cause")).to_contain_text("drives at zero")
    expect(c.testid("vcm-readout")).to_have_text("0.000")
    c.screenshot("estop")
    c.testid("banner-reset").click()
    expect(banner).to_be_hidden()
    c.wait_mode("idle", "holding")


def test_question_mark_shows_the_shortcuts(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "shortcuts")
    help_ = c.testid("shortcuts-help")
    expect(help_).to_be_hidden()
    c.page.locator("body").click(position={"x": 5, "y": 5})
    c.page.keyboard.press("?")
    expect(help_).to_be_visible()
    expect(help_).to_contain_text("E-STOP")
    expect(help_).to_contain_text("Esc")
    c.screenshot("shortcuts")
    c.page.keyboard.press("Escape")
    expect(help_).to_be_hidden()
    # Typed into a box, "?" is a character, not the help.
    c.testid("target-input").fill("")
    c.testid("target-input").press("?")
    expect(help_).to_be_hidden()


# --- 4: the control lease -------------------------------------------------------------------
def test_take_over_between_two_browsers_names_the_holder_and_can_be_cancelled(
    server: Server, consoles: Callable[..., Console]
) -> None:
    a = consoles(server, "lease-a")
    move_and_hold(a, 40.0)
    a_name = a.text("client-id")
    expect(a.testid("lease-release")).to_be_visible()
    b = consoles(server, "lease-b")
    b_name = b.text("client-id")
    expect(b.testid("lease-holder")).to_have_text(a_name)
    expect(b.testid("lease-since")).to_contain_text("since ")
    b.move_to("90")
    message = b.testid("message")
    expect(message).to_contain_text(f"another console has control: '{a_name}'")
    take = b.testid("message-take")
    expect(take).to_have_text("Take over")
    take.click()
    expect(b.testid("lease-confirm-text")).to_contain_text(f"'{a_name}'")
    b.testid("lease-confirm-cancel").click()
    expect(b.testid("lease-holder")).to_have_text(a_name)  # cancelled: nothing taken
    b.testid("lease-take").click()
    b.testid("lease-confirm-take").click()
    expect(b.testid("lease-holder")).to_have_text(f"{b_name} (this console)")
    expect(a.testid("lease-holder")).to_have_text(b_name)
    move_and_hold(b, 90.0)
    b.testid("lease-release").click()
    expect(a.testid("lease-holder")).to_have_text("free")
    move_and_hold(a, 45.0)  # free: the first command takes it
    expect(a.testid("lease-holder")).to_have_text(f"{a_name} (this console)")


# --- 5: moves, runs, diagnostics ------------------------------------------------------------
def test_the_moves_table_lists_the_last_moves_newest_first(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "moves-table")
    move_and_hold(c, 30.0)
    move_and_hold(c, 70.0)
    rows = c.testid("moves-table").locator("tbody tr")
    expect(rows).to_have_count(2, timeout=5_000)
    newest = rows.nth(0).locator("td")
    assert newest.nth(2).inner_text() == "70.000"
    assert newest.nth(3).inner_text() == "settled"
    settle = float(newest.nth(4).inner_text())
    assert 0.0 < settle < 2.0
    assert abs(float(newest.nth(5).inner_text())) <= 10  # final error, nm
    assert rows.nth(1).locator("td").nth(2).inner_text() == "30.000"


def test_a_recorded_run_opens_as_plots_and_downloads(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "runs")
    move_and_hold(c, 110.0)
    c.testid("tab-runs").click()
    panel = c.testid("runs-panel")
    expect(panel).to_be_visible()
    row = panel.locator("tbody tr").first
    expect(row.get_by_test_id("run-open")).to_be_visible(timeout=10_000)
    run_id = row.get_attribute("data-run-id")
    row.get_by_test_id("run-open").click()
    view = c.testid("run-view")
    expect(view).to_have_attribute("data-state", "open")
    for plot in ("run-plot-position", "run-plot-error", "run-plot-drives"):
        expect(c.testid(plot).locator("canvas")).to_have_count(1)
        assert int(c.testid(plot).get_attribute("data-y-ticks") or 0) >= 3, plot
    c.screenshot("run-open")
    with c.page.expect_download() as got:
        c.testid("run-download-csv").click()
    download = got.value
    assert download.suggested_filename == f"{run_id}.csv"
    rows = list(csv.DictReader(io.StringIO(Path(download.path()).read_text(encoding="utf-8"))))
    assert len(rows) > 100
    last = float(rows[-1]["position_um"])  # the run ends at rest, where the move took it
    assert abs(last - 110.0) < 0.05, last
    with c.page.expect_download() as got:
        c.testid("run-download-parquet").click()
    assert Path(got.value.path()).read_bytes()[:4] == b"PAR1"


def test_diagnostics_show_the_loop_the_clients_and_the_audit_log(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "diagnostics")
    move_and_hold(c, 25.0)
    c.testid("tab-diagnostics").click()
    panel = c.testid("diagnostics-panel")
    expect(panel).to_be_visible()
    row = c.testid("diagnostics-table").locator('tbody tr[data-axis="x"]')
    expect(row).to_have_count(1)
    lag = row.locator("td").nth(1).inner_text()
    p50, p99, worst = (float(v) for v in lag.split(" / "))
    assert 0.0 <= p50 <= p99 <= worst, lag
    assert "running" in row.locator("td").nth(4).inner_text()
    # "-" until the page's first diagnostics poll has answered (read as "-" in CI)
    expect(c.testid("telemetry-clients")).to_have_text(re.compile(r"^\d+"))
    clients = c.text("telemetry-clients")
    assert int(clients.split()[0]) >= 1, clients
    audit = c.testid("audit-table").locator("tbody")
    expect(audit).to_contain_text("move")
    expect(audit).to_contain_text(c.text("client-id"))


# --- 6: settings ----------------------------------------------------------------------------
def test_settings_round_trip_and_refusals_beside_the_field(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "settings")
    move_and_hold(c, 150.0)
    c.testid("tab-settings").click()
    expect(c.testid("settings-panel")).to_be_visible()
    tolerance = c.testid("setting-tolerance_nm")
    tolerance.fill("25")
    c.testid("setting-move_timeout_s").fill("8")
    c.testid("settings-apply").click()
    expect(c.testid("settings-status")).to_contain_text("applied")
    config = httpx.get(f"{server.base_url}/api/v1/config").json()
    assert config["tolerance_nm"] == 25 and config["move_timeout_s"] == 8
    # The page's ranges are the console's (a console.toml's 300 s was refused here at 120).
    c.testid("setting-move_timeout_s").fill("300")
    c.testid("settings-apply").click()
    expect(c.testid("settings-status")).to_contain_text("applied to x: move_timeout_s")
    assert httpx.get(f"{server.base_url}/api/v1/config").json()["move_timeout_s"] == 300

    # Checked on the page: out of the field's range, nothing is sent.
    tolerance.fill("0.2")
    c.testid("settings-apply").click()
    expect(c.testid("setting-tolerance_nm-error")).to_contain_text("1 to 10000 nm")
    assert httpx.get(f"{server.base_url}/api/v1/config").json()["tolerance_nm"] == 25

    # Refused by the console: limits that would exclude where the stage rests.
    c.testid("settings-revert").click()
    expect(tolerance).to_have_value("25")
    c.testid("setting-soft_max_um").fill("100")
    c.testid("settings-apply").click()
    error = c.testid("setting-soft_max_um-error")
    expect(error).not_to_be_empty()
    expect(c.testid("settings-status")).to_contain_text("refused")
    c.screenshot("refused")
    assert httpx.get(f"{server.base_url}/api/v1/config").json()["soft_max_um"] > 150

    c.page.reload()
    c.wait_live()
    c.testid("tab-settings").click()
    expect(c.testid("setting-tolerance_nm")).to_have_value("25")


# --- 7: dark mode ---------------------------------------------------------------------------
BACKGROUND = "() => getComputedStyle(document.body).backgroundColor"


def luminance(rgb: str) -> float:
    r, g, b = (int(v) for v in rgb.removeprefix("rgb(").removesuffix(")").split(",")[:3])
    return (0.2126 * r + 0.7152 * g + 0.0722 * b) / 255


def test_dark_mode_follows_the_system_and_the_toggle_persists(
    server: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(server, "dark", color_scheme="dark")
    assert luminance(c.page.evaluate(BACKGROUND)) < 0.2
    expect(c.testid("theme-toggle")).to_have_attribute("data-theme", "dark")
    c.screenshot("dark")
    c.testid("theme-toggle").click()
    expect(c.testid("theme-toggle")).to_have_attribute("data-theme", "light")
    assert luminance(c.page.evaluate(BACKGROUND)) > 0.8
    c.page.reload()
    c.wait_live()
    assert luminance(c.page.evaluate(BACKGROUND)) > 0.8  # the choice outlives the page
    # The plots are drawn in the theme too (rebuilt on the toggle, still drawing).
    c.testid("theme-toggle").click()
    assert luminance(c.page.evaluate(BACKGROUND)) < 0.2
    expect(c.testid("plot-position").locator("canvas")).to_have_count(1)


# --- several axes ---------------------------------------------------------------------------
def test_each_card_moves_its_own_axis_and_estop_stops_all(
    three_axes: Server, consoles: Callable[..., Console]
) -> None:
    c = consoles(three_axes, "three-axes")
    move_card(c, "y", 75.0)
    for other in ("x", "z"):
        assert abs(float(card(c, other).get_by_test_id("position-readout").inner_text())) < 0.05
    c.testid("estop-button").click()
    for name in ("x", "y", "z"):
        expect(card(c, name).get_by_test_id("mode-readout")).to_have_text("estop")
    expect(c.testid("banner-cause")).to_contain_text("every axis")
    c.screenshot("estop")
    c.testid("reset-button").click()
    expect(c.testid("fault-banner")).to_be_hidden()


def test_a_console_with_a_token_asks_for_it_and_goes_live_once_entered(
    browser: Browser, start_server: Callable[..., Server], screenshots: Path
) -> None:
    server = start_server(extra=("--token", "s3cret-token"))
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    try:
        c = Console(context.new_page(), server, screenshots, "token")
        c.page.goto(server.url)
        expect(c.testid("message")).to_contain_text("needs its token", timeout=10_000)
        expect(c.testid("settings-panel")).to_be_visible()  # where the token goes
        expect(c.testid("connection-status")).to_have_attribute("data-state", "stale")
        c.testid("token-input").fill("s3cret-token")
        c.testid("token-input").press("Tab")
        c.wait_live()
        expect(c.testid("message")).to_have_text("")
        move_and_hold(c, 33.0)  # commands carry it too
        assert not c.page_errors, c.page_errors
    finally:
        context.close()


# --- 8: the API docs, offline -----------------------------------------------------------------
@pytest.mark.parametrize(
    ("path", "title"), [("/docs", ".swagger-ui .info .title"), ("/redoc", "h1")]
)
def test_the_api_docs_render_with_no_internet(
    path: str, title: str, browser: Browser, server: Server
) -> None:
    context = browser.new_context()
    outside: list[str] = []

    def only_loopback(route: Route) -> None:
        url = route.request.url
        if url.startswith(server.base_url) or url.startswith("data:") or url.startswith("blob:"):
            route.continue_()
        else:
            outside.append(url)
            route.abort()

    try:
        page = context.new_page()
        page.route("**/*", only_loopback)
        page.goto(server.base_url + path)
        expect(page.locator(title).first).to_contain_text("piezo-vcm-console", timeout=20_000)
        assert not outside, f"{path} asked the internet for {outside}"
    finally:
        context.close()
