"""Commissioning from the page, in a real Chromium against a real console on its simulated
stage: the Commission button's progress and fits as they come, the result and the model the
axis then runs on; and Stop or E-STOP mid-commission, which leave the stage safe and the model
before in force."""

from __future__ import annotations

import httpx
from playwright.sync_api import expect

from tests.browser.conftest import Console

COMMISSION_TIMEOUT_MS = 90_000  # about 25 s on an idle machine


def axis_model(console: Console) -> str:
    axes = httpx.get(f"{console.server.base_url}/api/v1/axes", timeout=5.0).json()
    return str(axes[0]["model"])


def test_commission_from_the_page_measures_the_stage_and_builds_its_controller_on_it(
    console: Console,
) -> None:
    console.wait_live()
    assert axis_model(console) == "nominal"
    panel = console.testid("commission-panel")
    console.testid("commission-button").click()
    expect(panel).to_have_attribute("data-state", "running")
    console.wait_mode("commissioning")
    expect(console.testid("commission-cancel")).to_be_visible()
    expect(console.testid("commission-status")).to_contain_text("commissioning:")
    # Each fit shows as it comes, with its uncertainty and unit.
    steps = console.testid("commission-steps")
    expect(steps.locator("li[data-step=rest]")).to_contain_text("sensor noise", timeout=15_000)
    expect(steps.locator("li[data-step=rest]")).to_contain_text(" nm")
    expect(steps.locator("li[data-step=coil]")).to_contain_text("Ω", timeout=15_000)
    # Each experiment's readings, drawn as it ends: the reading and the coil current.
    caption = console.testid("commission-plot-caption")
    expect(caption).to_contain_text("coil current (dashed)")
    expect(console.testid("commission-plot").locator("polyline")).to_have_count(2)
    console.screenshot("commissioning")
    expect(panel).to_have_attribute("data-state", "done", timeout=COMMISSION_TIMEOUT_MS)
    for step in ("sliding", "breakaway", "pulses forward", "pulses backward"):
        expect(steps.locator(f'li[data-step="{step}"]')).to_contain_text("±")
    expect(steps.locator('li[data-step="tuning"]')).to_be_attached()
    # The last experiment before validation: the pulses, each step against its amplitude.
    expect(caption).to_contain_text("pulses backward: step")
    assert console.testid("commission-plot").locator("circle").count() == 15
    status = console.text("commission-status")
    assert "s of stage time" in status and "profile" in status, status
    expect(console.testid("commission-cancel")).to_be_hidden()
    console.screenshot("commissioned")
    # The profile was written in the data directory and says what the axis now runs on.
    profiles = sorted((console.server.data_dir / "profiles").glob("x-*.toml"))
    assert len(profiles) == 1, profiles
    text = profiles[0].read_text()
    kept = 'model = "commissioned"' in text
    assert kept or 'model = "nominal"' in text, text[:400]
    model = axis_model(console)
    if kept:
        assert model.startswith(f"profile {profiles[0]}"), model
        assert "measured model is in use" in status
    else:
        assert model == "nominal" and "model before is kept" in status
    # And the stage moves on it.
    console.move_to("250")
    console.wait_mode("holding", timeout_s=10.0)
    console.wait_position(250.0, 0.02)


def start_commissioning(console: Console) -> None:
    console.wait_live()
    console.testid("commission-button").click()
    console.wait_mode("commissioning")
    # Into an experiment that drives the table (past centring's first shot).
    expect(console.testid("commission-steps").locator("li[data-step=rest]")).to_be_attached(
        timeout=15_000
    )


def test_escape_mid_commission_stops_it_and_the_model_before_stays(console: Console) -> None:
    start_commissioning(console)
    console.page.keyboard.press("Escape")
    panel = console.testid("commission-panel")
    expect(panel).to_have_attribute("data-state", "stopped", timeout=10_000)
    expect(console.testid("commission-status")).to_contain_text("stop")
    mode = console.wait_mode("holding", "idle", timeout_s=10.0)
    console.screenshot("stopped")
    at_rest = console.wait_rest()
    assert axis_model(console) == "nominal"
    assert not (console.server.data_dir / "profiles").exists()
    # Stopped is at rest, held: the next move runs.
    console.move_to(f"{at_rest + 30.0:.3f}")
    console.wait_mode("holding", timeout_s=10.0)
    assert mode in ("holding", "idle")


def test_estop_mid_commission_zeroes_the_drives_and_the_model_before_stays(
    console: Console,
) -> None:
    start_commissioning(console)
    console.page.keyboard.press("Shift+Escape")
    expect(console.testid("commission-panel")).to_have_attribute(
        "data-state", "stopped", timeout=10_000
    )
    expect(console.testid("commission-status")).to_contain_text("e-stop")
    console.wait_mode("estop", timeout_s=5.0)
    state = httpx.get(f"{console.server.base_url}/api/v1/state", timeout=5.0).json()
    assert state["vcm_voltage_v"] == 0.0 and state["pzt_voltage_v"] == 0.0, state
    assert axis_model(console) == "nominal"
    assert not (console.server.data_dir / "profiles").exists()
    console.screenshot("estopped")


def test_cancel_stops_commissioning(console: Console) -> None:
    start_commissioning(console)
    console.testid("commission-cancel").click()
    expect(console.testid("commission-panel")).to_have_attribute(
        "data-state", "stopped", timeout=10_000
    )
    expect(console.testid("commission-status")).to_contain_text("cancelled")
    console.wait_mode("holding", "idle", timeout_s=10.0)
    assert axis_model(console) == "nominal"
