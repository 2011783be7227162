"""The operator console in a real Chromium against a real server: what an operator sees after
each action. Waits are on the page's readouts (wait_for_function), never fixed delays; where a
test must show that something does *not* happen, it samples the readouts over a short window.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import pytest
from numpy.typing import NDArray
from PIL import Image
from playwright.sync_api import Browser, Page, expect

from tests.browser.conftest import Console, Server, ServerExitedError

POSITION_TOL_UM = 0.01  # the target to 0.01 um
STEP_TOL_UM = 0.02  # a tweak to 0.02 um
STILL_TOL_UM = 0.05  # "not moving": readings agree to 0.05 um


def samples(console: Console, seconds: float, every_ms: int = 100) -> list[dict[str, str]]:
    """The readouts every every_ms for seconds (to show what does not change)."""
    out = []
    deadline = time.monotonic() + seconds
    while True:
        out.append(console.snapshot())
        if time.monotonic() >= deadline:
            return out
        console.page.wait_for_timeout(every_ms)


def assert_still(console: Console, position_um: float, seconds: float = 1.0) -> None:
    """Over the window the position stays where it was and nothing starts a move."""
    for s in samples(console, seconds):
        assert s["mode-readout"] in ("idle", "holding", "estop"), f"the stage moved: {s}"
        assert abs(float(s["position-readout"]) - position_um) <= STILL_TOL_UM, (
            f"the position left {position_um} um: {s}"
        )


def wait_still(console: Console, timeout_s: float = 10.0) -> float:
    """Wait until two readings 0.3 s apart agree to 0.02 um; return the position."""
    deadline = time.monotonic() + timeout_s
    before = console.number("position-readout")
    while True:
        console.page.wait_for_timeout(300)
        now = console.number("position-readout")
        if abs(now - before) <= 0.02:
            return now
        if time.monotonic() > deadline:
            raise AssertionError(f"the position never came to rest: {console.snapshot()}")
        before = now


def move_and_hold(console: Console, target_um: float) -> float:
    console.move_to(f"{target_um}")
    position = console.wait_position(target_um, POSITION_TOL_UM)
    console.wait_mode("holding")
    return position


# --- 1 -------------------------------------------------------------------------------------------
def test_page_loads_live_and_idle(console: Console) -> None:
    console.wait_connection("live")
    expect(console.testid("connection-status")).to_have_text("live")
    console.wait_mode("idle")
    assert console.number("position-readout") == pytest.approx(0.0, abs=0.05)
    console.screenshot("idle")


# --- 2 -------------------------------------------------------------------------------------------
def test_move_to_a_target_settles_and_holds(console: Console) -> None:
    console.wait_live()
    console.move_to("123.456")
    console.wait_for(
        "(r) => r('mode-readout') === 'holding'"
        " && Math.abs(parseFloat(r('position-readout')) - 123.456) <= 0.01",
        "holding at 123.456 +/- 0.01 um",
    )
    expect(console.testid("target-readout")).to_have_text("123.456")
    # While it holds, the error the operator reads stays inside the 10 nm tolerance.
    for s in samples(console, 1.0):
        assert s["mode-readout"] == "holding", s
        assert abs(float(s["position-readout"]) - 123.456) <= POSITION_TOL_UM, s
        assert abs(float(s["error-readout"])) <= 10, f"error beyond +/-10 nm while holding: {s}"
    expect(console.testid("message")).to_have_text("")
    console.screenshot("holding")
    # The move was recorded: the page shows the space its telemetry takes (from /health).
    console.wait_for(
        "(r) => /^[1-9][0-9]* kB$|^[0-9.]+ MB$/.test(r('storage-used'))",
        "the recorded telemetry's size on the page",
        10.0,
    )


# --- 3 -------------------------------------------------------------------------------------------
def test_tweak_by_the_selected_step(console: Console) -> None:
    console.wait_live()
    start = move_and_hold(console, 100.0)
    console.testid("jog-step").select_option("1")
    expect(console.testid("jog-step").locator("option:checked")).to_have_text("1 µm")
    console.testid("jog-plus").click()
    console.wait_position(start + 1.0, STEP_TOL_UM)
    end = console.wait_rest()
    assert end - start == pytest.approx(1.0, abs=STEP_TOL_UM)
    expect(console.testid("target-readout")).to_have_text("101.000")
    console.screenshot("tweaked")


# --- 4 -------------------------------------------------------------------------------------------
def test_hold_to_jog_moves_while_held_and_stops_on_release(console: Console) -> None:
    console.wait_live()
    start = move_and_hold(console, 100.0)
    console.testid("jog-step").select_option("1")  # continuous: 10 steps/s = 10 um/s
    console.testid("jog-plus").hover()
    console.page.mouse.down()
    try:
        held = samples(console, 1.0, every_ms=50)
        console.screenshot("jogging")  # not between the last reading and the release
        held += samples(console, 0.5, every_ms=50)
    finally:
        console.page.mouse.up()
    modes = [s["mode-readout"] for s in held]
    positions = [float(s["position-readout"]) for s in held]
    assert "jogging" in modes, f"the mode never showed jogging while held: {modes}"
    assert positions[-1] > start + 2.0, f"held 1.5 s at 10 um/s but moved {positions}"
    # Forward only: no reading while held is far behind the start.
    assert min(positions) > start - 1.0, positions
    console.wait_for("(r) => r('mode-readout') !== 'jogging'", "the jog ending on release", 5.0)
    assert console.text("mode-readout") in ("stopping", "holding")
    console.wait_mode("holding", timeout_s=10.0)
    first = console.number("position-readout")
    console.page.wait_for_timeout(500)
    second = console.number("position-readout")
    assert abs(second - first) <= STILL_TOL_UM, f"still moving after release: {first} -> {second}"
    assert console.text("mode-readout") == "holding"
    # It stopped near where it was released (it does not run on).
    assert second < positions[-1] + 5.0, (positions[-1], second)
    console.screenshot("released")


# --- 5 -------------------------------------------------------------------------------------------
def test_estop_zeroes_the_drives_refuses_moves_until_reset(console: Console) -> None:
    console.wait_live()
    move_and_hold(console, 200.0)
    console.testid("estop-button").click()
    console.wait_mode("estop", timeout_s=5.0)
    console.wait_for(
        "(r) => r('vcm-readout') === '0.000' && r('pzt-readout') === '0.0'",
        "VCM 0.000 V and PZT 0.0 V",
        5.0,
    )
    rest = wait_still(console)
    console.screenshot("estop")

    console.move_to("250")
    message = console.testid("message")
    expect(message).to_be_visible()
    expect(message).to_contain_text("estop")
    for s in samples(console, 1.0):
        assert s["mode-readout"] == "estop", s
        assert s["vcm-readout"] == "0.000" and s["pzt-readout"] == "0.0", s
        assert abs(float(s["position-readout"]) - rest) <= STILL_TOL_UM, s
    assert console.text("target-readout") != "250.000"
    console.screenshot("estop-move-refused")

    console.testid("reset-button").click()
    console.wait_mode("idle", timeout_s=5.0)
    expect(message).to_have_text("")
    console.screenshot("reset")


def test_a_reset_the_stage_refuses_says_why_on_the_page(console: Console) -> None:
    """The fault's cause still there: Reset is refused (409) with the reason, shown beside the
    controls, and the mode stays fault; with the cause gone, Reset clears it."""
    console.wait_live()
    api = f"{console.server.url}api/v1"
    assert httpx.post(f"{api}/sim/faults", json={"fault": "amplifier_overload"}).status_code == 202
    console.wait_mode("fault", timeout_s=5.0)
    console.testid("reset-button").click()
    message = console.testid("message")
    expect(message).to_contain_text("reset refused: the stage still reports amplifier overload")
    for s in samples(console, 0.5):
        assert s["mode-readout"] == "fault", s
    console.screenshot("reset-refused")
    assert httpx.delete(f"{api}/sim/faults").status_code == 200
    console.testid("reset-button").click()
    console.wait_mode("idle", timeout_s=5.0)
    expect(message).to_have_text("")


# --- 6 -------------------------------------------------------------------------------------------
def test_invalid_targets_are_refused_visibly_and_nothing_moves(console: Console) -> None:
    console.wait_live()
    start = move_and_hold(console, 100.0)
    message = console.testid("message")

    console.move_to("abc")
    expect(message).to_be_visible()
    expect(message).to_contain_text("abc")
    expect(message).to_contain_text("not a number")
    assert_still(console, start)
    expect(console.testid("target-readout")).to_have_text("100.000")
    console.screenshot("not-a-number")

    console.move_to("600")
    expect(message).to_contain_text("600")
    expect(message).to_contain_text("soft limits")
    expect(message).to_contain_text("485")  # the limit it is beyond
    expect(message).to_contain_text("µm")  # the page says µm where the server writes um
    expect(message).to_be_visible()
    assert_still(console, start)
    expect(console.testid("target-readout")).to_have_text("100.000")
    console.screenshot("beyond-limit")


# --- 7 -------------------------------------------------------------------------------------------
def focus_page(console: Console) -> None:
    """Click a neutral part of the page, as an operator does before using the keys (arrows in a
    focused select change the select, by design)."""
    console.page.get_by_role("heading", name="Live").click()


def test_arrow_key_tweaks_by_the_selected_step(console: Console) -> None:
    console.wait_live()
    start = move_and_hold(console, 100.0)
    console.testid("jog-step").select_option("10")
    focus_page(console)
    console.page.keyboard.press("ArrowRight")
    console.wait_position(start + 10.0, STEP_TOL_UM)
    end = console.wait_rest()
    assert end - start == pytest.approx(10.0, abs=STEP_TOL_UM)
    console.page.keyboard.press("ArrowLeft")
    console.wait_position(start, STEP_TOL_UM)
    assert console.wait_rest() == pytest.approx(start, abs=STEP_TOL_UM)
    console.screenshot("arrow-tweak")


def escape_during_keyboard_jog(console: Console) -> tuple[list[dict[str, str]], float]:
    console.wait_live()
    move_and_hold(console, 100.0)
    console.testid("jog-step").select_option("1")
    focus_page(console)
    console.page.keyboard.down("ArrowRight")
    try:
        console.wait_mode("jogging", timeout_s=5.0)
        console.page.keyboard.press("Escape")
        console.wait_for("(r) => r('mode-readout') !== 'jogging'", "the jog stopping", 5.0)
        after = samples(console, 1.5)
        console.screenshot("escape")
    finally:
        console.page.keyboard.up("ArrowRight")
    return after, float(after[0]["position-readout"])


def test_escape_stops_a_keyboard_jog(console: Console) -> None:
    """Escape stops: once pressed the jog ends, stays ended and the stage comes to rest."""
    after, first = escape_during_keyboard_jog(console)
    modes = [s["mode-readout"] for s in after]
    assert "jogging" not in modes, f"jogging again after Escape: {modes}"
    last = float(after[-1]["position-readout"])
    # A jog this slow (10 um/s) stick-slips in slips of a micrometre or two, and a slip under
    # way when Escape lands ends where it ends (the stop may then bring the table back to where
    # it could halt). Jogging on would have gone 15 um in these 1.5 s.
    assert abs(last - first) <= 3.0, f"moved on after Escape: {first} -> {last}: {after}"


# --- 8 -------------------------------------------------------------------------------------------
def restart_on(start_server: Callable[..., Server], port: int, attempts: int = 10) -> Server:
    """A new server on the same port; retry while the port is briefly unavailable."""
    for attempt in range(attempts):
        try:
            return start_server(port)
        except ServerExitedError as exc:
            if "cannot listen" not in str(exc) or attempt == attempts - 1:
                raise
            time.sleep(0.2)
    raise AssertionError("unreachable")


def test_server_restart_under_the_page_goes_stale_then_live(
    console: Console, server: Server, start_server: Callable[..., Server]
) -> None:
    console.wait_live()
    move_and_hold(console, 50.0)
    url_before = console.page.url

    assert server.terminate() in (0, -15), server.log()
    console.wait_connection("stale", timeout_s=10.0)
    expect(console.testid("connection-status")).to_contain_text("stale")
    banner = console.testid("fault-banner")  # a stale page says so where it cannot be missed
    expect(banner).to_have_attribute("data-kind", "stale")
    expect(console.testid("banner-cause")).to_contain_text("stale")
    console.screenshot("stale")

    again = restart_on(start_server, server.port)
    assert again.port == server.port
    console.wait_connection("live", timeout_s=20.0)
    expect(banner).to_be_hidden()
    # The readouts come from the new server (a fresh stage: idle at 0 um), without a reload.
    console.wait_mode("idle")
    console.wait_position(0.0, 0.05)
    assert console.page.url == url_before
    assert console.page.evaluate("performance.getEntriesByType('navigation').length") == 1
    # And it takes commands again.
    console.move_to("20")
    console.wait_position(20.0, POSITION_TOL_UM)
    console.wait_mode("holding")
    console.screenshot("live-again")


# --- 9 -------------------------------------------------------------------------------------------
PLOTS = {
    # plot container: the colours of its series (console.js)
    "plot-position": [(0x1C, 0x7E, 0xD6)],  # position (the target's dark dashes match the axes)
    "plot-error": [(0xE8, 0x59, 0x0C)],
    "plot-drives": [(0x2B, 0x8A, 0x3E), (0xC9, 0x2A, 0x2A)],
    "plot-ivsc": [(0x5F, 0x3D, 0xC4), (0xF0, 0x8C, 0x00)],
}
# Pixels of the plot's canvas in one of the colours: how many, and the rows they span.
COLOUR_PIXELS = """([el, colours]) => {
  const c = el.querySelector('canvas');
  if (!c || !c.width || !c.height) return {count: -1, top: 0, bottom: 0, height: 0};
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let count = 0, top = c.height, bottom = -1;
  for (let i = 0; i < d.length; i += 4) {
    const hit = colours.some(([r, g, b]) => d[i + 3] > 200 && Math.abs(d[i] - r) < 24
      && Math.abs(d[i + 1] - g) < 24 && Math.abs(d[i + 2] - b) < 24);
    if (hit) {
      count++;
      const row = Math.floor(i / 4 / c.width);
      top = Math.min(top, row); bottom = Math.max(bottom, row);
    }
  }
  return {count, top, bottom, height: c.height};
}"""


def test_plots_draw_the_telemetry(console: Console) -> None:
    console.wait_live()
    move_and_hold(console, 150.0)
    for testid, colours in PLOTS.items():
        plot = console.testid(testid)
        expect(plot.locator("canvas")).to_have_count(1)
        handle = plot.element_handle()
        try:
            # The traces are drawn: the series' colours cover a line's worth of pixels.
            console.page.wait_for_function(
                f"(arg) => ({COLOUR_PIXELS})(arg).count > 30",
                arg=[handle, [list(c) for c in colours]],
                timeout=10_000,
                polling=100,
            )
            if testid == "plot-position":
                # The move from 0 to 150 um is on it: the position trace spans the plot's
                # height (the plotting area is about a third of the canvas).
                px = console.page.evaluate(COLOUR_PIXELS, [handle, [list(c) for c in colours]])
                assert px["bottom"] - px["top"] >= px["height"] // 4, (testid, px)
        finally:
            handle.dispose()
        picture = Image.open(io.BytesIO(plot.locator("canvas").screenshot())).convert("RGB")
        assert picture.width >= 300 and picture.height >= 100, (testid, picture.size)
        colours_seen = picture.getcolors(maxcolors=1 << 16)
        assert colours_seen is None or len(colours_seen) > 10, f"{testid} is blank"
    console.screenshot("plots")


# --- the --no-viser flag ---------------------------------------------------------------------
def test_no_viser_server_shows_no_scene(browser: Browser, server: Server) -> None:
    """Started with --no-viser, the console shows no 3D scene panel (no stub of /scene here)."""
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    try:
        page = context.new_page()
        with page.expect_response("**/api/v1/scene") as scene:
            page.goto(server.url)
        assert scene.value.json() == {"viser_port": None}
        expect(page.get_by_test_id("scene")).to_be_hidden()
    finally:
        context.close()


# --- the viser scene -----------------------------------------------------------------------------
def scene_picture(page: Page) -> NDArray[np.int16]:
    """The 3D scene's frame as the operator sees it, as RGB pixels."""
    png = page.get_by_test_id("scene").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def pzt_columns(picture: NDArray[np.int16]) -> NDArray[np.int64]:
    """The columns of the PZT block's orange pixels (the left edge, where viser's orange
    software-rendering notice bar sits, excluded)."""
    r, g, b = picture[..., 0], picture[..., 1], picture[..., 2]
    orange = (r > 140) & (g > 60) & (g < 150) & (b < 100) & (r - b > 90)
    orange[:, :40] = False
    return np.nonzero(orange)[1]


def pzt_block_x(picture: NDArray[np.int16]) -> float:
    columns = pzt_columns(picture)
    assert columns.size > 20, f"the PZT block is not in the scene ({columns.size} orange pixels)"
    return float(columns.mean())


def test_the_3d_scene_renders_and_the_table_moves_with_the_stage(
    browser: Browser, start_server: Callable[..., Server], screenshots: Path
) -> None:
    """With viser on (through the API's own port), the scene shows the stage (not a blank canvas)
    and a move of 300 um visibly moves the table between two screenshots."""
    server = start_server(viser=True)
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    context.set_default_timeout(60_000)  # WebGL through SwiftShader is slow
    try:
        page = context.new_page()
        console = Console(page, server, screenshots, "3d-scene")
        page.goto(server.url)
        console.wait_live()
        page.frame_locator('[data-testid="scene"]').locator("canvas").first.wait_for()
        # Wait for the stage's parts to be drawn: many distinct colours, not a blank canvas,
        # and the PZT block among them (on a busy machine the parts arrive one by one).
        deadline = time.monotonic() + 60.0
        before = scene_picture(page)
        while len(np.unique(before.reshape(-1, 3), axis=0)) < 200 or pzt_columns(before).size < 20:
            assert time.monotonic() < deadline, "the 3D canvas stayed blank for 60 s"
            time.sleep(0.5)
            before = scene_picture(page)
        drawn = np.any(np.abs(before - 255) > 40, axis=2).mean()
        assert drawn > 0.03, f"only {drawn:.1%} of the scene is drawn"
        Image.fromarray(before.astype(np.uint8)).save(screenshots / "browser-3d-scene-0um.png")

        move_and_hold(console, 300.0)
        time.sleep(0.5)  # the scene refreshes at 15 Hz; let its last frames arrive
        after = scene_picture(page)
        Image.fromarray(after.astype(np.uint8)).save(screenshots / "browser-3d-scene-300um.png")
        # The PZT block (orange, whatever the mode) rides with the table: 300 um magnified x100
        # is 30 mm in the scene, a few tens of pixels to the right.
        shift = pzt_block_x(after) - pzt_block_x(before)
        assert shift > 10.0, f"the table did not visibly move: the PZT block moved {shift:.1f} px"
        assert not console.page_errors, f"uncaught script errors: {console.page_errors}"
    finally:
        context.close()


# --- the control lease between two pages ---------------------------------------------------------
def test_a_second_page_is_refused_until_it_takes_over_and_then_the_first_is(
    console: Console, browser: Browser, server: Server, screenshots: Path
) -> None:
    """Each page proves control with the lease token it was given, not with its name: page B's
    move is refused naming page A until B takes over; then A's is refused naming B."""
    console.wait_live()
    move_and_hold(console, 50.0)
    a_name = console.text("client-id")
    expect(console.testid("lease-holder")).to_have_text(f"{a_name} (this console)")
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    try:
        other = Console(context.new_page(), server, screenshots, "second-page")
        other.page.goto(server.url)
        other.wait_live()
        b_name = other.text("client-id")
        assert b_name != a_name
        expect(other.testid("lease-holder")).to_have_text(a_name)
        other.move_to("80")
        expect(other.testid("message")).to_contain_text(f"another console has control: '{a_name}'")
        for s in samples(console, 0.3):
            assert abs(float(s["target-readout"]) - 50.0) < 1e-3, s
        other.screenshot("refused")

        other.testid("lease-take").click()
        expect(other.testid("lease-confirm-text")).to_contain_text(f"'{a_name}'")
        other.testid("lease-confirm-take").click()
        expect(other.testid("lease-holder")).to_have_text(f"{b_name} (this console)")
        expect(console.testid("lease-holder")).to_have_text(b_name)
        move_and_hold(other, 80.0)
        console.move_to("20")
        expect(console.testid("message")).to_contain_text(f"'{b_name}'")
        console.screenshot("taken-over")
        # Stop is anyone's: page A stops page B's hold-to-jog, and B's renewals (B still holds
        # the button) do not start it again. A jog, because it lasts as long as it is held: a
        # move of 0.2 s could end before a click on a busy machine reaches the console.
        other.testid("jog-step").select_option("1")  # 10 um/s
        other.testid("jog-plus").hover()
        other.page.mouse.down()
        try:
            other.wait_mode("jogging", timeout_s=5.0)
            console.testid("stop-button").click()
            expect(other.testid("message")).to_contain_text("a stop ended this jog")
            other.wait_mode("holding", timeout_s=10.0)
            first = other.number("position-readout")
            other.page.wait_for_timeout(600)  # three renewals' worth, the button still held
            assert other.text("mode-readout") == "holding"
            assert abs(other.number("position-readout") - first) <= STILL_TOL_UM
        finally:
            other.page.mouse.up()
        assert not other.page_errors, other.page_errors
    finally:
        context.close()
