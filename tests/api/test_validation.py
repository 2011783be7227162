"""Invalid input is refused with 422 naming the field (and the limit), and the stage does nothing;
the soft limits are enforced and can be changed through /config."""

from __future__ import annotations

import time
from typing import Any

import httpx
import pytest

from backend.records import Mode
from backend.runtime.commands import JOG_SPEED_UM_S, SETTING_LIMITS
from backend.runtime.console_config import AxisSpec, ConfigError
from tests.api.conftest import (
    TOLERANCE_NM,
    Server,
    get_state,
    move,
    move_and_settle,
    wait_for_move,
)

JSON = {"content-type": "application/json"}
HOME_UM = 40.0
HELD = ("holding", "precision")


def _hold_at_home(client: httpx.Client) -> dict[str, Any]:
    state = get_state(client)
    if state["mode"] not in HELD or abs(state["target_um"] - HOME_UM) > 1e-9:
        move_and_settle(client, target_um=HOME_UM)
        state = get_state(client)
    return state


def _moves_in_audit(server: Server) -> int:
    return sum(1 for e in server.audit() if e["command"] == "move")


def _assert_nothing_happened(
    client: httpx.Client, server: Server, before: dict[str, Any], moves_before: int
) -> None:
    """200 control ticks later the stage still holds where it was, and no move was accepted."""
    while True:
        state = get_state(client)
        if state["seq"] - before["seq"] >= 200:
            break
        time.sleep(0.02)
    # Holding may touch up by one sensor step (precision for a few ms): neither is motion.
    assert state["mode"] in HELD and before["mode"] in HELD
    assert state["target_um"] == before["target_um"]
    assert abs(state["position_um"] - before["position_um"]) <= 0.02
    assert _moves_in_audit(server) == moves_before


@pytest.mark.parametrize(
    ("path", "raw", "named"),
    [
        ("/move", '{"target_um": NaN}', "target_um"),
        ("/move", '{"target_um": Infinity}', "target_um"),
        ("/move", '{"target_um": -Infinity}', "target_um"),
        ("/move", '{"target_um": 1e309}', "target_um"),
        ("/move", '{"by_um": NaN}', "by_um"),
        ("/move", '{"target_um": "12"}', "target_um"),
        ("/move", '{"target_um": true}', "target_um"),
        ("/move", '{"target_um": 1e308}', "target_um"),
        ("/move", '{"target_um": -1e308}', "target_um"),
        ("/move", '{"by_um": 1e308}', "by_um"),
        ("/move", "{}", "target_um"),
        ("/move", '{"target_um": null}', "target_um"),
        ("/move", '{"target_um": 50, "speed_um_s": 10}', "speed_um_s"),
        ("/move", '{"target_um": 50, "by_um": 1}', "by_um"),
        ("/move", "[50]", "body"),
        ("/move", "target_um=50", "body"),
        ("/jog", '{"step_um": NaN}', "step_um"),
        ("/jog", '{"step_um": "1"}', "step_um"),
        ("/jog", '{"step_um": 1e308}', "step_um"),
        ("/jog", "{}", "step_um"),
        ("/jog/continuous", '{"velocity_um_s": Infinity}', "velocity_um_s"),
        ("/jog/continuous", '{"velocity_um_s": "50"}', "velocity_um_s"),
        ("/jog/continuous", '{"velocity_um_s": 1e308}', "velocity_um_s"),
        ("/jog/continuous", '{"velocity_um_s": 50, "extra": 1}', "extra"),
    ],
)
def test_invalid_input_is_422_naming_the_field_and_the_stage_does_not_move(
    api: httpx.Client, shared_server: Server, path: str, raw: str, named: str
) -> None:
    before = _hold_at_home(api)
    moves_before = _moves_in_audit(shared_server)
    response = api.post(path, content=raw, headers=JSON)
    assert response.status_code == 422, response.text
    assert named in response.text
    _assert_nothing_happened(api, shared_server, before, moves_before)


@pytest.mark.parametrize("target_um", [485.5, 490.0, -5.5, -50.0])
def test_a_target_outside_the_soft_limits_is_422_naming_the_limits(
    api: httpx.Client, shared_server: Server, target_um: float
) -> None:
    before = _hold_at_home(api)
    moves_before = _moves_in_audit(shared_server)
    response = api.post("/move", json={"target_um": target_um})
    assert response.status_code == 422
    text = response.text
    assert "target_um" in text and "-5" in text and "485" in text, text
    _assert_nothing_happened(api, shared_server, before, moves_before)


def test_a_relative_move_beyond_the_soft_limits_is_422_naming_by_um(api: httpx.Client) -> None:
    _hold_at_home(api)
    response = api.post("/move", json={"by_um": 450.0})
    assert response.status_code == 422
    assert "by_um" in response.text and "485" in response.text


def test_long_moves_to_the_ends_of_the_soft_range_settle_without_a_fault(server: Server) -> None:
    with server.client() as client:
        for target_um in (40.0, 470.0, 40.0, 485.0, 300.0, -5.0, 480.0, -5.0):
            record = wait_for_move(client, move(client, target_um=target_um))
            assert record["status"] == "settled", record
            assert abs(record["metrics"]["final_error_nm"]) <= TOLERANCE_NM


def test_config_changes_the_soft_limits_and_they_are_enforced(api: httpx.Client) -> None:
    config = api.get("/config").json()
    assert config["soft_min_um"] == pytest.approx(-5.0)
    assert config["soft_max_um"] == pytest.approx(485.0)
    assert config["tolerance_nm"] == pytest.approx(10.0)

    response = api.patch("/config", json={"soft_min_um": 10.0, "soft_max_um": 200.0})
    assert response.status_code == 200, response.text
    assert response.json()["soft_min_um"] == pytest.approx(10.0)
    config = api.get("/config").json()
    assert config["soft_min_um"] == pytest.approx(10.0)
    assert config["soft_max_um"] == pytest.approx(200.0)

    high = api.post("/move", json={"target_um": 250.0})
    assert high.status_code == 422
    assert "target_um" in high.text and "200" in high.text
    low = api.post("/move", json={"target_um": 5.0})
    assert low.status_code == 422
    assert "target_um" in low.text and "10" in low.text
    record = wait_for_move(api, move(api, target_um=150.0))
    assert record["status"] == "settled"

    response = api.patch("/config", json={"soft_min_um": -5.0, "soft_max_um": 485.0})
    assert response.status_code == 200
    assert wait_for_move(api, move(api, target_um=250.0))["status"] == "settled"


def test_a_setting_has_one_range_the_config_file_the_api_and_the_page_agree_on(
    api: httpx.Client,
) -> None:
    """A console.toml with move_timeout_s = 300 loaded while the API and the page allowed at
    most 120 s: the page then refused every Apply. Each range now comes from one table, and
    GET /config gives it to the page."""
    before = api.get("/config").json()
    limits = before["limits"]
    assert limits == {
        key: {"min": limit.low, "max": limit.high, "unit": limit.unit}
        for key, limit in SETTING_LIMITS.items()
    }
    # and the fastest continuous jog (the page's hold-to-jog runs at most at it)
    jog = JOG_SPEED_UM_S
    assert before["jog_speed_um_s"] == {"min": jog.low, "max": jog.high, "unit": "um/s"}
    too_fast = api.post("/jog/continuous", json={"velocity_um_s": jog.high * 1.01})
    assert too_fast.status_code == 422 and "velocity_um_s" in too_fast.text, too_fast.text
    try:
        for key, limit in limits.items():
            for end in (limit["min"], limit["max"]):
                AxisSpec.build("x", settings={key: end}, where="axes.x.")  # the file loads it
                response = api.patch("/config", json={key: end})  # and the API takes it
                assert response.status_code == 200, (key, end, response.text)
            for beyond in (limit["min"] * 0.99, limit["max"] * 1.01):
                with pytest.raises(ConfigError, match=f"axes.x.{key} must be"):
                    AxisSpec.build("x", settings={key: beyond}, where="axes.x.")
                response = api.patch("/config", json={key: beyond})
                assert response.status_code == 422 and key in response.text, response.text
    finally:
        restored = api.patch("/config", json={key: before[key] for key in limits})
        assert restored.status_code == 200, restored.text


def test_the_modes_and_what_each_means_come_from_the_console(api: httpx.Client) -> None:
    """The page's mode sets (which modes show a following error, which are latched) are read
    from GET /modes, in telemetry's code order, rather than spelt again in the page."""
    modes = api.get("/modes").json()
    assert [(m["mode"], m["code"]) for m in modes] == [(m.value, m.code) for m in Mode]
    assert {m["mode"] for m in modes if m["latched"]} == {"fault", "estop"}
    assert {m["mode"] for m in modes if m["tracking"]} == {"rough", "precision", "holding"}
    moving = {m["mode"] for m in modes if m["moving"]}
    assert moving == {"rough", "precision", "jogging", "stopping", "commissioning"}


@pytest.mark.parametrize(
    ("raw", "named"),
    [
        ('{"soft_min_um": 300, "soft_max_um": 100}', "soft_max_um"),
        ('{"soft_max_um": 1000}', "soft_max_um"),
        ('{"soft_min_um": -100}', "soft_min_um"),
        ('{"soft_min_um": NaN}', "soft_min_um"),
        ('{"soft_max_um": Infinity}', "soft_max_um"),
        ('{"soft_max_um": "200"}', "soft_max_um"),
        ('{"tolerance_nm": 0}', "tolerance_nm"),
        ('{"move_timeout_s": -1}', "move_timeout_s"),
        ('{"controller": "warp"}', "controller"),
        ('{"soft_limit_um": 100}', "soft_limit_um"),
    ],
)
def test_an_invalid_config_patch_is_422_and_changes_nothing(
    api: httpx.Client, raw: str, named: str
) -> None:
    before = api.get("/config").json()
    response = api.patch("/config", content=raw, headers=JSON)
    assert response.status_code == 422, response.text
    assert named in response.text
    assert api.get("/config").json() == before


@pytest.mark.parametrize(
    ("raw", "msg"),
    [
        ('{"target_um": 1e309}', "Input should be a finite number"),
        ('{"target_um": NaN}', "Input should be a finite number"),
        ('{"target_um": 1e308}', "target_um: the target 1e+308 um is outside the soft limits"),
    ],
)
def test_a_bad_number_gets_one_error_at_its_field_in_words_a_user_can_read(
    api: httpx.Client, raw: str, msg: str
) -> None:
    """One error per bad field, at the field: not a second "should be None" for the number
    that may be left out, nor 300 digits of 1e308 written out."""
    response = api.post("/move", content=raw, headers=JSON)
    assert response.status_code == 422
    (error,) = response.json()["detail"]
    assert error["loc"] == ["body", "target_um"]
    assert error["msg"].startswith(msg) and len(error["msg"]) < 120, error["msg"]
