"""A commissioned profile on a live console: `serve --profile` builds the axis's controller on
it. On a stage with twice the reference friction the nominal model crawls (stick-slip); the
commissioned one settles the same moves within a second."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.api.conftest import Server, move, wait_for_move, wait_for_state

DOUBLE_FRICTION = "coulomb_friction_n = 5.0\nstatic_friction_n = 6.0\n"
TARGETS_UM = (300.0, 120.0, 400.0)


@pytest.fixture(scope="module")
def plant_and_profile(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("commissioned")
    plant = folder / "sticky.toml"
    plant.write_text(DOUBLE_FRICTION)
    profile = folder / "sticky-profile.toml"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "backend.cli",
            "commission",
            "--plant",
            str(plant),
            "--out",
            str(profile),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert profile.is_file()
    return plant, profile


def _settle_times(server: Server, until_slow: bool = False) -> list[float | None]:
    """Each target's settle time (None: not settled). With until_slow, the first move still
    under way after 1.5 s of stage time is stopped and the trial ends there: it cannot settle
    within 1 s, and a crawling move would run to its timeout."""
    times: list[float | None] = []
    with server.client() as api:
        assert api.post("/lease/takeover").status_code == 200
        wait_for_state(api, lambda s: s["mode"] in ("idle", "holding"), 10.0, "at rest")
        for target in TARGETS_UM:
            move_id = move(api, target_um=target)
            if until_slow:
                sent_s = api.get("/state").json()["time_s"]
                state = wait_for_state(
                    api,
                    lambda s, t0=sent_s: (
                        s["mode"] not in ("rough", "precision") or s["time_s"] - t0 > 1.5
                    ),
                    15.0,
                    "the move ended or 1.5 s of stage time passed",
                )
                if state["mode"] in ("rough", "precision"):
                    assert api.post("/stop").status_code == 202
                    assert wait_for_move(api, move_id)["status"] == "stopped"
                    times.append(None)
                    return times
            record = wait_for_move(api, move_id, timeout_s=15.0)
            metrics = record["metrics"] or {}
            times.append(metrics.get("settle_s") if record["status"] == "settled" else None)
            if api.get("/state").json()["mode"] == "fault":  # a move that timed out latches
                assert api.post("/reset").status_code == 202
            wait_for_state(api, lambda s: s["mode"] in ("idle", "holding"), 10.0, "at rest")
    return times


def test_serve_with_a_profile_drives_the_stage_it_was_measured_on(
    plant_and_profile: tuple[Path, Path], tmp_path: Path
) -> None:
    plant, profile = plant_and_profile
    tuned = Server(
        tmp_path / "tuned", "--no-viser", "--plant", str(plant), "--profile", str(profile)
    )
    try:
        with tuned.client() as api:
            axes = api.get("/axes").json()
        assert axes[0]["model"].startswith(f"profile {profile} (commissioned model"), axes[0]
        tuned_times = _settle_times(tuned)
    finally:
        tuned.terminate()
    nominal = Server(tmp_path / "nominal", "--no-viser", "--plant", str(plant))
    try:
        nominal_times = _settle_times(nominal, until_slow=True)
    finally:
        nominal.terminate()
    assert all(t is not None and t <= 1.0 for t in tuned_times), tuned_times
    assert any(t is None or t > 1.0 for t in nominal_times), nominal_times


def test_serve_with_a_bad_profile_exits_2_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("version = 1\nstage = 3\nwhat = true\n")
    done = subprocess.run(
        [sys.executable, "-m", "backend.cli", "serve", "--port", "0", "--profile", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    assert "--profile" in done.stderr and "what" in done.stderr, done.stderr
