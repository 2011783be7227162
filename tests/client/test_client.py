"""The Python client against a real server: moves settle within 10 nm, refusals raise typed
errors carrying the server's words, recorded runs come back as numpy arrays, telemetry streams."""

from __future__ import annotations

import asyncio
import concurrent.futures
import itertools
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from backend.benchmarks.server import write_console_toml
from backend.client import (
    AsyncConsoleClient,
    AuthError,
    ConflictError,
    ConsoleClient,
    ConsoleError,
    MoveFailed,
    MoveTimeout,
    NotFoundError,
    ValidationError,
)
from tests.api.conftest import TOLERANCE_NM, TOLERANCE_UM, Server
from tests.client.conftest import wait_at_rest


def test_move_waits_and_returns_the_metrics_within_10_nm(console: ConsoleClient) -> None:
    metrics = console.move(target_um=123.45)
    assert metrics["settled"] is True
    assert abs(metrics["final_error_nm"]) <= TOLERANCE_NM
    assert 0 < metrics["settle_s"] < 5
    assert isinstance(metrics["move_id"], str) and metrics["move_id"]
    state = console.state()
    assert state["mode"] == "holding"
    assert abs(state["position_um"] - 123.45) <= TOLERANCE_UM


def test_relative_moves_and_jogs_add_to_the_target(console: ConsoleClient) -> None:
    console.move(target_um=100.0)
    console.move(by_um=2.5)
    metrics = console.jog(-0.5)
    assert abs(metrics["final_error_nm"]) <= TOLERANCE_NM
    assert abs(console.state()["target_um"] - 102.0) < 1e-9


def test_move_without_wait_returns_the_id_at_once(console: ConsoleClient) -> None:
    accepted = console.move(target_um=40.0, wait=False)
    assert set(accepted) == {"move_id"}
    assert console.move_status(accepted["move_id"])["status"] in ("queued", "moving", "settled")
    metrics = console.wait_move(accepted["move_id"])
    assert abs(metrics["final_error_nm"]) <= TOLERANCE_NM


def test_a_target_outside_the_soft_limits_raises_validation_error_naming_it(
    console: ConsoleClient,
) -> None:
    before = console.state()
    with pytest.raises(ValidationError) as caught:
        console.move(target_um=10_000.0)
    error = caught.value
    assert error.status_code == 422 and error.field == "target_um"
    assert "soft limits" in str(error) and "485" in str(error)
    assert console.state()["target_um"] == before["target_um"]


def test_nan_and_unknown_fields_are_refused_with_the_servers_reason(
    console: ConsoleClient,
) -> None:
    with pytest.raises(ValidationError) as caught:
        console.move(target_um=math.nan)
    assert caught.value.status_code == 422 and str(caught.value)
    with pytest.raises(ValidationError) as caught:
        console.set_config(no_such_setting=1.0)
    assert caught.value.field == "no_such_setting"
    with pytest.raises(ValueError, match="exactly one"):
        console.move(target_um=1.0, by_um=1.0)


def test_another_client_holding_the_lease_raises_conflict_naming_the_holder(
    server: Server, console: ConsoleClient
) -> None:
    console.acquire()
    with ConsoleClient(server.base_url, client_id="second-operator") as other:
        with pytest.raises(ConflictError) as caught:
            other.move(target_um=10.0)
        assert caught.value.status_code == 409
        assert "python-client" in str(caught.value)
        other.acquire(takeover=True)
        assert other.lease()["holder"] == "second-operator" and other.lease()["yours"]
        assert console.lease()["yours"] is False
        with pytest.raises(ConflictError, match="second-operator"):
            console.move(target_um=10.0)
        # A client named like the holder is not the holder: the lease token is the proof.
        with (
            ConsoleClient(server.base_url, client_id="second-operator") as namesake,
            pytest.raises(ConflictError),
        ):
            namesake.move(target_um=10.0)
        assert other.move(target_um=12.0)["settled"] is True
    # Closing the client gave the lease back.
    assert console.lease()["holder"] is None


def test_estop_latches_until_reset(console: ConsoleClient) -> None:
    console.estop()
    deadline = time.monotonic() + 5
    while console.state()["mode"] != "estop" and time.monotonic() < deadline:
        time.sleep(0.02)
    state = console.state()
    assert state["mode"] == "estop" and state["vcm_voltage_v"] == 0.0
    with pytest.raises(ConflictError) as caught:
        console.move(target_um=20.0)
    assert str(caught.value)
    console.reset()
    assert wait_at_rest(console)["mode"] == "idle"
    assert abs(console.move(target_um=20.0)["final_error_nm"]) <= TOLERANCE_NM


def test_a_stopped_move_raises_move_failed_with_its_status(console: ConsoleClient) -> None:
    console.move(target_um=10.0)
    accepted = console.move(target_um=400.0, wait=False)
    console.stop()
    with pytest.raises(MoveFailed) as caught:
        console.wait_move(accepted["move_id"])
    assert caught.value.record["status"] in ("stopped", "superseded")
    assert caught.value.move_id == accepted["move_id"]


def test_a_move_not_done_in_time_raises_move_timeout(console: ConsoleClient) -> None:
    console.move(target_um=10.0)
    with pytest.raises(MoveTimeout) as caught:
        console.move(target_um=450.0, timeout_s=0.0)
    assert "not finished within 0 s" in str(caught.value)
    console.wait_move(caught.value.move_id)


def test_unknown_ids_raise_not_found(console: ConsoleClient) -> None:
    with pytest.raises(NotFoundError):
        console.move_status("no-such-move")
    with pytest.raises(NotFoundError):
        console.run_telemetry("20000101-000000-001")


def test_a_recorded_run_downloads_into_numpy_arrays(console: ConsoleClient) -> None:
    console.move(target_um=5.0)
    before = console.latest_run()
    console.move(target_um=55.0)
    run = console.latest_run()
    assert run is not None and (before is None or run["run_id"] != before["run_id"])
    assert run["status"] == "complete"
    data = console.run_telemetry(run["run_id"])
    assert data["seq"].dtype == np.int64 and data["t_s"].dtype == np.float64
    assert len(data["seq"]) == run["samples"] > 100
    assert np.all(np.diff(data["seq"]) == 1)
    assert np.allclose(np.diff(data["t_s"]), 1e-3, atol=1e-6)
    assert abs(data["position_um"][-1] - 55.0) <= TOLERANCE_UM
    assert {"rough", "holding"} <= set(data["mode"].tolist())


def test_telemetry_streams_samples_with_consecutive_seq(console: ConsoleClient) -> None:
    samples = list(itertools.islice(console.telemetry(), 300))
    seqs = [s["seq"] for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + 300))
    assert {"t_s", "position_um", "target_um", "vcm_voltage_v", "pzt_voltage_v", "mode"} <= set(
        samples[0]
    )


def test_a_token_server_raises_auth_error_without_the_token(token_server: Server) -> None:
    with ConsoleClient(token_server.base_url) as anonymous:
        for call in (anonymous.state, lambda: anonymous.move(target_um=10.0)):
            with pytest.raises(AuthError) as caught:
                call()
            assert caught.value.status_code == 401 and "token" in str(caught.value)
    with ConsoleClient(token_server.base_url, token="s3cret") as client:
        assert client.state()["mode"] == "idle"  # nothing moved
        assert abs(client.move(target_um=10.0)["final_error_nm"]) <= TOLERANCE_NM
        samples = itertools.islice(client.telemetry(), 50)  # the token goes to the socket too
        assert len(list(samples)) == 50


def test_an_unreachable_console_raises_console_error() -> None:
    with (
        ConsoleClient("http://127.0.0.1:9", timeout_s=2) as client,
        pytest.raises(ConsoleError) as caught,
    ):
        client.state()
    assert caught.value.status_code is None and "cannot reach" in str(caught.value)


def test_the_async_client_moves_refuses_and_streams(server: Server) -> None:
    async def session() -> tuple[dict[str, Any], list[dict[str, Any]], str]:
        async with AsyncConsoleClient(server.base_url, client_id="async-script") as client:
            await client.acquire(takeover=True)
            metrics = await client.move(target_um=77.7)
            try:
                await client.move(target_um=-1000.0)
            except ValidationError as exc:
                refused = str(exc)
            else:
                refused = ""
            samples = []
            async for sample in client.telemetry():
                samples.append(sample)
                if len(samples) == 100:
                    break
            await client.release()
            return metrics, samples, refused

    # In a thread of its own: a session-scoped Playwright (the browser tests) keeps an event
    # loop running on the main thread, where asyncio.run() would refuse to start.
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        metrics, samples, refused = pool.submit(asyncio.run, session()).result(timeout=60)
    assert abs(metrics["final_error_nm"]) <= TOLERANCE_NM
    assert "soft limits" in refused
    assert [s["seq"] for s in samples] == list(range(samples[0]["seq"], samples[0]["seq"] + 100))
    assert all(abs(s["position_um"] - 77.7) <= TOLERANCE_UM for s in samples)


@pytest.fixture
def xy_server(tmp_path: Path) -> Iterator[Server]:
    config = tmp_path / "console.toml"
    write_console_toml(config, 2)
    server = Server(tmp_path / "data", "--no-viser", "--config", str(config))
    yield server
    server.terminate()


def test_an_axis_view_and_a_coordinated_move_on_a_two_axis_console(xy_server: Server) -> None:
    with ConsoleClient(xy_server.base_url, client_id="xy-script") as console:
        assert [a["name"] for a in console.axes()] == ["x", "y"]
        y = console.axis("y")
        assert y.axis_name == "y" and console.axis_name is None
        metrics = y.move(target_um=210.0)
        assert abs(metrics["final_error_nm"]) <= TOLERANCE_NM
        assert y.state()["position_um"] == pytest.approx(210.0, abs=TOLERANCE_UM)
        assert console.state()["target_um"] is None  # the first axis, x, did not move
        y.set_config(soft_max_um=300.0)
        with pytest.raises(ValidationError, match="300"):
            y.move(target_um=350.0)
        assert console.config()["soft_max_um"] == pytest.approx(485.0)

        record = console.move_all({"x": 40.0, "y": 120.0})
        assert record["status"] == "settled" and record["start_spread_ms"] < 1.0
        for axis, target in (("x", 40.0), ("y", 120.0)):
            assert abs(record["axes"][axis]["metrics"]["final_error_nm"]) <= TOLERANCE_NM
            view = console.axis(axis)
            assert view.state()["position_um"] == pytest.approx(target, abs=TOLERANCE_UM)
        with pytest.raises(ValidationError, match=r"targets_um\.y"):
            console.move_all({"x": 100.0, "y": 400.0})  # beyond y's 300 um: nothing moves
        assert console.state()["target_um"] == pytest.approx(40.0)

        samples = []
        for sample in console.telemetry():
            samples.append(sample)
            if {s["axis"] for s in samples} == {"x", "y"} and len(samples) >= 200:
                break
        only_y = []
        for sample in y.telemetry():
            only_y.append(sample)
            if len(only_y) == 50:
                break
        assert {s["axis"] for s in only_y} == {"y"}
        y.close()  # a view closes nothing
        assert console.health()["status"] == "ok"


def test_two_axes_of_one_async_client_take_the_lease_with_their_first_moves_at_once(
    xy_server: Server,
) -> None:
    """Both first moves go out before either answer (no lease token yet): the server gives the
    lease to one and refuses the other, "another console has control", though that console is
    the same client. The IOC's grid scan failed so (and, before its refusals toggled DMOV,
    hung). A command sent while the client holds no token waits for the one before it, and
    goes with the token that brought back. (A retry after the refusal lost in CI when the
    refusal's answer came back before the grant's.)"""

    async def session() -> list[dict[str, Any]]:
        async with AsyncConsoleClient(xy_server.base_url, client_id="xy-async") as client:
            x, y = client.axis("x"), client.axis("y")
            moves = await asyncio.gather(
                x.move(target_um=60.0, wait=False), y.move(target_um=30.0, wait=False)
            )
            for view, accepted in zip((x, y), moves, strict=True):
                while (await view.move_status(accepted["move_id"]))["status"] in (
                    "queued",
                    "moving",
                ):
                    await asyncio.sleep(0.05)
            return [await v.move_status(m["move_id"]) for v, m in zip((x, y), moves, strict=True)]

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        records = pool.submit(asyncio.run, session()).result(timeout=60)
    assert [r["status"] for r in records] == ["settled", "settled"], records
