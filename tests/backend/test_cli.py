"""The command line as a user runs it: a real process, its exit status, stdout and stderr."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


def run(*args: str, timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "backend.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


def test_identify_json_recovers_table_1_within_2_percent() -> None:
    done = run("identify", "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert set(result["identified"]) == {
        "shaft_mass_kg",
        "vcm_damping_ns_per_m",
        "coil_inductance_h",
        "coil_resistance_ohm",
        "force_constant_n_per_a",
        "back_emf_constant_vs_per_m",
    }
    assert max(result["relative_error"].values()) < 0.02


def test_identify_on_a_changed_plant_file(tmp_path: Path) -> None:
    plant = tmp_path / "plant.toml"
    plant.write_text("coil_resistance_ohm = 4.2\nshaft_mass_kg = 0.07\n")
    result = json.loads(run("identify", "--plant", str(plant), "--json").stdout)
    assert result["identified"]["coil_resistance_ohm"] == pytest.approx(4.2, rel=0.02)
    assert result["identified"]["shaft_mass_kg"] == pytest.approx(0.07, rel=0.02)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("table_mass_kg = -1\n", "table_mass_kg"),
        ("no_such_key = 1\n", "no_such_key"),
        ("coulomb_friction_n = 'a lot'\n", "coulomb_friction_n"),
    ],
)
def test_bad_plant_file_exits_2_with_one_line_naming_the_key(
    tmp_path: Path, text: str, key: str
) -> None:
    plant = tmp_path / "plant.toml"
    plant.write_text(text)
    done = run("identify", "--plant", str(plant))
    assert done.returncode == 2
    assert done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0]


def test_unknown_command_exits_2_with_one_line() -> None:
    done = run("launch-rockets")
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1


def test_a_family_of_no_stages_exits_2_naming_the_flag_and_its_range() -> None:
    done = run("bench", "commission", "--family", "0")
    assert done.returncode == 2 and done.stdout == ""
    assert "--family must be 1..1000 stages, got 0" in done.stderr


def test_bench_sim_speed_only_prints_figures() -> None:
    done = run("bench", "sim", "--no-reference", "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["sim_time_s"] == 5.0
    assert result["real_time_factor"] > 5  # the figure itself is the benchmark's, not a test's
    # The pattern goes ~440 um out and ~340 um back and ends between the two holds.
    assert 100 < result["final_position_um"] < 250
    assert result["integrator"]["linear_steps"] > 0


def test_bench_server_drives_every_axis_with_moves_the_console_accepts() -> None:
    done = run(
        "bench",
        "server",
        "--axes",
        "2",
        "--clients",
        "2",
        "--seconds",
        "5",
        "--idle-seconds",
        "1",
        "--json",
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["axes"] == ["x", "y"]
    assert result["moves"] >= 8 and result["moves_refused"] == 0, result["refusals"]
    for axis in ("x", "y"):
        per = result["per_axis"][axis]
        assert per["ticks"] > 4000 and per["samples_lost_per_client"] == [0, 0], (axis, per)


@pytest.mark.solo
def test_bench_realtime_moves_a_board_on_its_own_clock_and_shows_the_stall() -> None:
    realtime = ("bench", "realtime", "--minutes", "0.1", "--hogs", "0", "--clients", "2")
    done = run(*realtime, "--lockstep-moves", "2", "--json", timeout_s=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    rt = result["realtime"]
    # Whether each move settles in time on a loaded CI machine is the bench's figure, not this
    # test's: here every move must reach the board (none refused) and the stall be shown.
    assert rt["moves"] == 4 and not rt["refusals"], rt
    assert result["lockstep"]["settled_share"] == 1.0, result["lockstep"]
    stall = rt["stall"]
    assert "error" not in stall, stall
    assert stall["zeroed_after_ms"] <= stall["horizon_ms"] + 1, stall
    assert "played the last of its" in stall["fault"], stall  # the board's horizon, named


def test_bench_store_measures_a_small_store_and_its_queries_find_what_they_ask() -> None:
    done = run(
        "bench", "store", "--axes", "2", "--moves", "2000", "--telemetry-gb", "0.02", "--json"
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["index"]["moves"] == 2000 and result["index"]["runs"] >= 1
    # Parquet is smaller than the CSV the recorder used to write, for the same samples.
    assert result["sizes"]["csv_over_parquet"] > 1.0
    assert result["throughput"]["axes"] == 2 and result["throughput"]["samples_per_s"] > 0
    queries = result["queries"]
    assert queries["moves, page at offset 90,000"]["rows"] == 0  # past the last of 2000
    assert queries["moves that failed (one page)"]["rows"] > 0
    assert result["retention"]["telemetry_gb_after"] <= 0.9 * result["index"]["telemetry_gb"]


def test_bench_soak_keeps_the_store_consistent_and_a_killed_server_loses_under_a_second() -> None:
    done = run("bench", "soak", "--minutes", "0.5", "--clients", "2", "--json", timeout_s=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    store = result["store"]
    assert result["moves_sent"] >= 15 and not result["refused"], result
    assert store["runs_inconsistent_count"] == 0, store["runs_inconsistent"]
    assert store["moves_without_telemetry_count"] == 0, store["moves_without_telemetry"]
    assert store["audit_unreadable"] == 0 and store["audit_indexed"] == store["audit_lines"]
    kill = result["sigkill"]
    assert kill["mode_at_kill"] == "jogging", kill
    assert kill["status_after_restart"] == "interrupted" and 0 <= kill["lost_s"] <= 1.0, kill


def test_commission_writes_a_profile_and_will_not_overwrite_one(tmp_path: Path) -> None:
    out = tmp_path / "stage.toml"
    done = run("commission", "--out", str(out), "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["profile"] == str(out) and out.is_file()
    assert result["stage_time_s"] <= 60.0
    mass = result["measured"]["total_mass_kg"]
    assert mass["unit"] == "kg" and mass["value"] == pytest.approx(0.944, rel=0.02)
    assert result["model"] in ("commissioned", "nominal")
    again = run("commission", "--out", str(out))
    assert again.returncode == 2 and "--out" in again.stderr and "exists" in again.stderr
    # The profile's model is what `bench limit --profile` bounds the moves on.
    limit = run("bench", "limit", "--profile", str(out), "--random-count", "3", "--json")
    assert limit.returncode == 0, limit.stderr
    bound = json.loads(limit.stdout)
    assert bound["model"] == "profile" and len(bound["random"]["each"]) == 3
    for move in bound["paper"]:
        assert 0.02 < move["bound_s"] < move["settle_s"], move
        assert move["ratio"] == pytest.approx(move["settle_s"] / move["bound_s"])
    refused = run("bench", "limit", "--random-count", "0")
    assert refused.returncode == 2 and "--random-count must be 1..10000" in refused.stderr


def test_bench_jog_shows_slow_jogs_straight_and_stops_where_they_were() -> None:
    done = run("bench", "jog", "--seeds", "2", "--json")
    assert done.returncode == 0, done.stderr
    jogs = json.loads(done.stdout)["jogs"]
    assert set(jogs) == {"10", "50", "100", "-50", "250"}
    for v in ("10", "50", "100", "-50"):
        lo, hi = jogs[v]["speed_um_s"]
        assert abs(lo / float(v) - 1) < 0.05 and abs(hi / float(v) - 1) < 0.05, jogs[v]
        assert jogs[v]["worst_off_line_um"] < 0.8 and jogs[v]["worst_after_stop_um"] < 0.8
        assert jogs[v]["holding_after_stop"] == 2
    bad = run("bench", "commission", "--plant", "granite")
    assert bad.returncode == 2 and "no bench plant 'granite'" in bad.stderr, bad.stderr


def test_bench_commission_prints_both_models_on_the_plants_asked_for() -> None:
    # Two of the nine: the reference, and one the nominal model drives badly (each plant's
    # commissioning and tuning is about 14 s of this test's CPU).
    names = ["reference", "weak motor (3.0 N/A, 5.5 ohm)"]
    asked = [a for name in names for a in ("--plant", name)]
    done = run("bench", "commission", "--count", "5", *asked, "--json", timeout_s=300)
    assert done.returncode == 0, done.stderr
    plants = json.loads(done.stdout)["plants"]
    assert set(plants) == set(names)
    for name, x in plants.items():
        assert "error" not in x, (name, x)
        assert x["commissioned"]["moves"] == 5 and x["reference"]["moves"] == 5
        assert x["commissioned"]["settled_within_1_s"] == 1.0, (name, x["commissioned"])


def test_bench_realtime_lists_a_move_that_was_refused_among_those_not_settled() -> None:
    """A move the console refused (or never answered) has a record without a target: a
    10-minute run on the compose demo with two CPU hogs ended in a TypeError there, its
    figures lost."""
    from backend.benchmarks.realtime import _figures, miss_line

    refused = {"status": "refused", "metrics": None, "sent_s": 597.0, "had_s": None}
    figures = _figures([refused], [])
    assert figures["settled_within_1_5_s"] == 0 and len(figures["misses"]) == 1
    line = miss_line("x", figures["misses"][0])
    assert "sent at 597.00 s" in line and "- -> - um, refused" in line, line
