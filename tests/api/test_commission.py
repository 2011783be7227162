"""Commissioning a live axis from the API (`POST /commission`): the console measures the stage
(rest, coil, sliding, breakaway, PZT pulses), fits each quantity with its uncertainty, checks
the measured model with validation moves and writes a profile. A user notices that a refused
start changes nothing and says why; that while it runs the axis is in `commissioning` and an
ordinary move, jog or configuration change is refused; that Cancel ends it at once on the
model the axis ran on; and that a full run on a board on its own clock over TCP ends `done`
with six fits as true as on the simulator (and the gains tuned on them), a profile that loads,
and a stage that settles moves afterwards. (The full run on the simulated stage is the page's,
in tests/browser/test_commission_page.py.)"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from backend.benchmarks.harness import Emulator, stopping
from backend.client import ConsoleClient
from backend.control.stage_profile import load_profile
from tests.api.conftest import (
    CLIENT_ID,
    REST_MODES,
    TOLERANCE_NM,
    Server,
    get_state,
    move,
    move_and_settle,
    wait_for_move,
    wait_for_state,
)

pytestmark = pytest.mark.timeout(120)

STEPS = ["rest", "coil", "sliding", "breakaway", "pulses forward", "pulses backward"]
# About 35 s on the realtime emulator (the tuning included).
FULL_RUN_TIMEOUT_S = 90.0


@pytest.fixture
def start_emulator() -> Iterator[Callable[..., Emulator]]:
    with stopping(Emulator) as start:
        yield start


def _view(client: httpx.Client) -> dict[str, Any]:
    response = client.get("/commission")
    assert response.status_code == 200, response.text
    view: dict[str, Any] = response.json()
    return view


def _refused(response: httpx.Response, words: str) -> None:
    assert response.status_code == 409, response.text
    assert words in response.json()["detail"], response.text


def _profiles(server: Server) -> list[Path]:
    return sorted((server.data_dir / "profiles").glob("*"))


def _wait_ended(client: httpx.Client, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        view = _view(client)
        if view["state"] != "running":
            return view
        if time.monotonic() > deadline:
            raise AssertionError(f"commissioning still running after {timeout_s} s: {view}")
        time.sleep(0.02)


def _assert_measured(job: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The six fits in order, each value finite with a finite uncertainty and a unit, then (if
    the controller was tuned on them) the gains chosen, if any: (measured values, gains) by
    name."""
    names = [s["step"] for s in job["steps"]]
    assert names in (STEPS, [*STEPS, "tuning"]), names
    measured: dict[str, Any] = {}
    gains: dict[str, Any] = {}
    for step in job["steps"]:
        # Tuning that found nothing better than the controller's own figures chose no gains.
        assert step["values"] or step["step"] == "tuning", step
        for key, m in step["values"].items():
            assert math.isfinite(m["value"]), (step["step"], key, m)
            assert math.isfinite(m["uncertainty"]) and m["uncertainty"] >= 0, (key, m)
            assert isinstance(m["unit"], str), (key, m)
            if step["step"] == "tuning":
                gains[key] = m
            else:
                assert m["unit"], (step["step"], key, m)
                measured[key] = m
    return measured, gains


def _assert_profile(server: Server, job: dict[str, Any], stage_words: str) -> None:
    """The profile written is the one file in <data_dir>/profiles, it loads, and it holds what
    the job reported."""
    assert "s of stage time" in job["message"], job["message"]
    measured, gains = _assert_measured(job)
    path = Path(job["profile"])
    assert _profiles(server) == [path]
    assert path.parent == server.data_dir / "profiles" and path.name.startswith("x-")
    assert path.suffix == ".toml"
    profile = load_profile(path)
    assert stage_words in profile.stage, profile.stage
    assert set(profile.measured) == set(measured)
    for key, m in measured.items():
        assert profile.measured[key].value == pytest.approx(m["value"]), key
        assert profile.measured[key].unit == m["unit"], key
    # The gains the controller runs with: the tuning's, if validation kept the tuned model.
    chosen = gains if job["validation"]["gains_kept"] else {}
    assert profile.gains == pytest.approx({k: m["value"] for k, m in chosen.items()})
    assert job["model"] in ("commissioned", "nominal"), job
    assert profile.model == job["model"]
    assert job["validation"]["kept"] is (job["model"] == "commissioned"), job["validation"]
    assert job["validation"]["moves"] == 12, job["validation"]
    assert profile.validation == job["validation"]


def _assert_runs_on(console: ConsoleClient, job: dict[str, Any]) -> None:
    model = console.axes()[0]["model"]
    if job["model"] == "commissioned":
        assert model.startswith(f"profile {job['profile']}"), model
    else:
        assert model == "nominal", model
    assert console.commission_status()["model"] == job["model"]


def _assert_settles(console: ConsoleClient, target_um: float) -> None:
    metrics = console.move(target_um=target_um, timeout_s=10.0)
    assert metrics["settled"] is True, metrics
    assert abs(metrics["final_error_nm"]) <= TOLERANCE_NM, metrics
    state = console.state()
    assert state["mode"] == "holding" and abs(state["position_um"] - target_um) <= 0.02, state


def test_a_refused_commissioning_changes_nothing_and_says_why(
    start_server: Callable[..., Server], tmp_path: Path
) -> None:
    server = start_server(tmp_path, "--no-viser")
    with server.client() as api, server.client("bystander") as other:
        assert api.post("/lease").status_code == 200
        before = _view(api)
        assert before["state"] == "none" and before["model"] == "nominal", before
        assert before["steps"] == [] and before["profile"] is None

        # Another console holds control: refused, naming the holder.
        _refused(other.post("/commission"), f"another console has control: {CLIENT_ID!r}")
        assert _view(api) == before
        assert get_state(api)["mode"] in REST_MODES

        # A move under way: commissioning starts only at rest, and the move goes on.
        move_id = move(api, target_um=450.0)
        wait_for_state(api, lambda s: s["mode"] not in REST_MODES, 2.0, "moving")
        _refused(api.post("/commission"), "commissioning starts only at rest")
        assert _view(api) == before
        record = wait_for_move(api, move_id)
        assert record["status"] == "settled", record

        # E-STOP latched: reset first.
        assert api.post("/estop").status_code == 202
        wait_for_state(api, lambda s: s["mode"] == "estop", 2.0, "in e-stop")
        _refused(api.post("/commission"), "reset first")
        assert _view(api) == before
        assert get_state(api)["mode"] == "estop"
        assert api.post("/reset").status_code == 202
        wait_for_state(api, lambda s: s["mode"] == "idle", 5.0, "idle after reset")

        # One under way: a second start is refused, and the first goes on as it was.
        started = api.post("/commission")
        assert started.status_code == 202, started.text
        first = started.json()
        assert first["state"] == "running" and first["client"] == CLIENT_ID, first
        _refused(api.post("/commission"), "being commissioned already")
        _refused(api.post("/axes/x/commission"), "being commissioned already")
        now = _view(api)
        assert now["state"] == "running", now
        assert (now["started"], now["client"]) == (first["started"], first["client"])
        assert api.post("/commission/cancel").status_code == 202
        ended = _wait_ended(api, 5.0)
        assert ended["state"] == "stopped" and ended["started"] == first["started"], ended
    assert _profiles(server) == []
    # Every refusal is in the audit log with its reason.
    refused = [
        e["result"]
        for e in server.audit()
        if e["command"] == "commission" and e["result"] != "accepted"
    ]
    assert len(refused) == 5, refused
    assert sum("only at rest" in r for r in refused) == 1, refused
    assert sum("being commissioned already" in r for r in refused) == 2, refused


def test_while_commissioning_runs_a_move_is_refused_and_cancel_ends_it_at_once(
    start_server: Callable[..., Server], tmp_path: Path
) -> None:
    server = start_server(tmp_path, "--no-viser")
    with server.client() as api:
        started = api.post("/commission")
        assert started.status_code == 202, started.text
        wait_for_state(api, lambda s: s["mode"] == "commissioning", 2.0, "commissioning")

        # Moves, jogs and configuration changes are refused while it runs (in an experiment
        # or between them, in tuning or validation), saying why; the commissioning goes on.
        for method, path, body in (
            ("POST", "/move", {"target_um": 300.0}),
            ("POST", "/jog", {"step_um": 1.0}),
            ("POST", "/jog/continuous", {"velocity_um_s": 10.0}),
            ("PATCH", "/config", {"tolerance_nm": 50.0}),
        ):
            refused = api.request(method, path, json=body)
            assert refused.status_code == 409, (path, refused.text)
            assert "is being commissioned" in refused.json()["detail"], refused.text
        assert api.get("/config").json()["tolerance_nm"] == 10.0
        assert _view(api)["state"] == "running"
        refusals = [e for e in server.audit() if e["result"] == "refused: commissioning"]
        assert len(refusals) == 4, refusals

        # Cancel, from a client without the lease (as Stop): over within a few seconds.
        cancelled_at = time.monotonic()
        bystander = httpx.post(f"{server.base_url}/api/v1/commission/cancel", timeout=10.0)
        assert bystander.status_code == 202, bystander.text
        ended = _wait_ended(api, 3.0)
        assert time.monotonic() - cancelled_at < 3.0
        assert ended["state"] == "stopped", ended
        assert "cancelled" in (ended["message"] or ""), ended
        assert ended["profile"] is None and ended["finished"] is not None, ended
        wait_for_state(api, lambda s: s["mode"] in REST_MODES, 5.0, "at rest")
        assert api.get("/axes").json()[0]["model"] == "nominal"
        assert not (server.data_dir / "profiles").exists()

        # The axis is the operator's again: a move settles on the model it ran on.
        move_and_settle(api, target_um=200.0)


@pytest.mark.solo
def test_commissioning_a_board_on_its_own_clock_over_tcp_ends_done(
    start_emulator: Callable[..., Emulator],
    start_server: Callable[..., Server],
    tmp_path: Path,
) -> None:
    emulator = start_emulator("--realtime")
    assert emulator.mode == "realtime"
    server = start_server(tmp_path, "--stage", emulator.tcp_url, "--no-viser")
    with ConsoleClient(server.base_url, client_id=CLIENT_ID) as console:
        assert console.diagnostics()["board_realtime"] is True
        before = console.commission_status()
        assert before["state"] == "none" and before["model"] == "nominal", before
        job = console.commission(wait=True, timeout_s=FULL_RUN_TIMEOUT_S)
        d = console.diagnostics()
        host = {k: d[k] for k in ("realtime_text", "lag_p99_ms", "lag_max_ms", "overruns")}
        assert job["state"] == "done", f"{job['message']}\nhost: {host}"
        assert job["client"] == CLIENT_ID and job["finished"] >= job["started"], job
        assert console.state()["mode"] != "commissioning"
        _assert_profile(server, job, f"the stage at {emulator.tcp_url}")
        # Measured through the board's plans as on the simulator: the coil to 10 % (played
        # late, its steps read 5.4 ohm for 3.66), and pulses that fired.
        values = {k: v["value"] for step in job["steps"] for k, v in step["values"].items()}
        assert abs(values["coil_resistance_ohm"] / 3.657 - 1.0) < 0.1, values
        assert abs(values["coil_inductance_h"] / 0.094 - 1.0) < 0.1, values
        assert values["pzt_step_gain_forward_m"] > 0.0 and values["pzt_step_gain_backward_m"] > 0.0
        _assert_runs_on(console, job)
        _assert_settles(console, 300.0)
        link = console.diagnostics()["link"]
        assert link["link_up"] is True and link["links_lost"] == 0, link
