"""`piezo-console scenario` as a user runs it: a real process, its exit status, its JSON, the files
it writes with --out, and its refusals (exit 2, one line naming the option, nothing written)."""

from __future__ import annotations

import csv
import itertools
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from backend.scenario.runner import random_targets

ROOT = Path(__file__).resolve().parents[2]
MOVE_KEYS = {
    "start_um",
    "target_um",
    "rough_s",
    "settle_s",
    "final_error_nm",
    "true_final_error_nm",
    "overshoot_um",
    "pulses",
    "settled",
}
TELEMETRY_COLUMNS = [
    "t_s",
    "target_um",
    "position_um",
    "true_position_um",
    "vcm_voltage_v",
    "pzt_voltage_v",
    "coil_current_a",
    "mode",
    "u_eq_v",
    "delta_u_v",
]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def scenario(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "backend.cli", "scenario", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=ROOT,
    )


def json_of(done: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    assert done.returncode == 0, done.stderr
    result: dict[str, Any] = json.loads(done.stdout)
    return result


def assert_well_formed(result: dict[str, Any], name: str, moves: int) -> None:
    assert set(result) == {"scenario", "controller", "sim_time_s", "wall_time_s", "moves"}
    assert result["scenario"] == name
    assert result["controller"] == "hybrid"  # the default
    assert 0 < result["wall_time_s"] < result["sim_time_s"]  # faster than real time
    assert len(result["moves"]) == moves
    for m in result["moves"]:
        assert set(m) == MOVE_KEYS
        assert isinstance(m["pulses"], int) and isinstance(m["settled"], bool)


@pytest.fixture(scope="module")
def paper_json() -> dict[str, Any]:
    return json_of(scenario("paper", "--json"))


def test_paper_json_has_the_documented_keys_and_both_moves_settle(
    paper_json: dict[str, Any],
) -> None:
    assert_well_formed(paper_json, "paper", 2)
    assert paper_json["sim_time_s"] == pytest.approx(5.0)
    forward, backward = paper_json["moves"]
    assert (forward["start_um"], forward["target_um"], backward["target_um"]) == (0.0, 450.0, 200.0)
    assert backward["start_um"] == pytest.approx(450.0, abs=0.01)
    for m in (forward, backward):
        assert m["settled"] is True
        assert m["settle_s"] is not None and 0 < m["settle_s"] <= 0.35
        assert m["rough_s"] is not None and m["rough_s"] < m["settle_s"]
        assert abs(m["final_error_nm"]) <= 10.0
        assert abs(m["true_final_error_nm"]) <= 10.0
        assert m["overshoot_um"] >= 0.0


def test_moves_json_runs_the_given_targets() -> None:
    result = json_of(scenario("moves", "--targets", "100,250.5", "--json"))
    assert_well_formed(result, "moves", 2)
    assert result["sim_time_s"] == pytest.approx(3.0)  # 1.5 s per move by default
    first, second = result["moves"]
    assert first["start_um"] == 0.0
    # um -> m -> um: 100 comes back as 99.99999999999999 (a float artefact, not a bug)
    assert first["target_um"] == pytest.approx(100.0, abs=1e-9)
    assert second["target_um"] == pytest.approx(250.5, abs=1e-9)
    assert second["start_um"] == pytest.approx(100.0, abs=0.01)
    assert all(m["settled"] and abs(m["final_error_nm"]) <= 10.0 for m in result["moves"])


def test_random_json_draws_its_targets_from_the_seed() -> None:
    result = json_of(scenario("random", "--count", "3", "--seed", "4", "--json"))
    assert_well_formed(result, "random", 3)
    targets = [m["target_um"] for m in result["moves"]]
    assert targets == pytest.approx([t * 1e6 for t in random_targets(3, 4)])
    assert all(20.0 <= t <= 480.0 for t in targets)
    assert result["moves"][0]["start_um"] == 250.0
    assert all(m["settled"] for m in result["moves"])


def test_out_writes_1_khz_telemetry_and_a_figure(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = json_of(scenario("moves", "--targets", "100,250.5", "--json", "--out", str(out)))
    assert sorted(p.name for p in out.iterdir()) == ["figure.png", "telemetry.csv"]
    with (out / "telemetry.csv").open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    assert rows[0] == TELEMETRY_COLUMNS
    data = rows[1:]
    assert len(data) == round(1000 * result["sim_time_s"]) == 3000
    col = {name: [row[i] for row in data] for i, name in enumerate(TELEMETRY_COLUMNS)}
    t = [float(v) for v in col["t_s"]]
    assert t[0] == 0.0
    assert all(abs(b - a - 1e-3) < 1e-9 for a, b in itertools.pairwise(t))
    assert set(col["mode"]) <= {"idle", "rough", "precision", "holding"}
    assert {"rough", "holding"} <= set(col["mode"])
    assert float(col["target_um"][0]) == 100.0 and float(col["target_um"][-1]) == 250.5
    assert abs(float(col["position_um"][-1]) - 250.5) <= 0.010 + 1e-9
    for name in TELEMETRY_COLUMNS:
        if name != "mode":
            [float(v) for v in col[name]]  # every cell a number
    png = (out / "figure.png").read_bytes()
    assert png.startswith(PNG_SIGNATURE)
    assert len(png) > 10_000


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["paper", "--controller", "fuzzy"], ["--controller", "fuzzy"]),
        (["marathon"], ["scenario", "marathon"]),
        (["moves", "--targets", "100,490"], ["--targets", "490", "-5", "485"]),
        (["moves", "--targets", "-6"], ["--targets", "-6"]),
        (["moves", "--targets", "100,abc"], ["--targets", "abc"]),
        (["moves", "--targets", "nan"], ["--targets", "nan"]),
        (["paper", "--window-s", "0.1"], ["--window-s", "0.1"]),
        (["random", "--count", "many"], ["--count", "many"]),
    ],
    ids=[
        "unknown-controller",
        "unknown-scenario",
        "above-soft-limit",
        "below-soft-limit",
        "not-a-number",
        "nan",
        "window-too-short",
        "count-not-an-integer",
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(
    tmp_path: Path, args: list[str], names: list[str]
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    done = scenario(*args, "--json", "--out", str(out))
    assert done.returncode == 2
    assert done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    for name in names:
        assert name in lines[0]
    assert list(out.iterdir()) == []  # not even a temporary file


@pytest.mark.parametrize(
    ("text", "key"),
    [("table_mass_kg = -1\n", "table_mass_kg"), ("friction = 2\n", "friction")],
)
def test_bad_plant_file_exits_2_naming_the_option_and_the_key(
    tmp_path: Path, text: str, key: str
) -> None:
    plant = tmp_path / "plant.toml"
    plant.write_text(text)
    out = tmp_path / "out"  # does not exist: must not be created
    done = scenario("paper", "--plant", str(plant), "--json", "--out", str(out))
    assert done.returncode == 2
    assert done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert "--plant" in lines[0] and key in lines[0]
    assert not out.exists()


def test_missing_plant_file_exits_2(tmp_path: Path) -> None:
    done = scenario("paper", "--plant", str(tmp_path / "none.toml"))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--plant" in lines[0]
