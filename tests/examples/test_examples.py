"""The automation examples, run as a user runs them, one after another against one real server:
each works the first time (no lease left held by the one before) and reports what it claims."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from backend.benchmarks.server import write_console_toml
from backend.client import ConsoleClient
from tests.api.conftest import TOLERANCE_NM, Server

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "examples"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    server = Server(tmp_path_factory.mktemp("examples-console"), "--no-viser")
    yield server
    server.terminate()


def run(
    args: list[str], cwd: Path, timeout_s: float = 120.0, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        args,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
        env=None if env is None else {**os.environ, **env},
    )
    assert result.returncode == 0, f"{args} exited {result.returncode}: {result.stderr}"
    return result


def lease_holder(server: Server) -> str | None:
    with ConsoleClient(server.base_url, release_on_close=False) as console:
        holder: str | None = console.lease()["holder"]
        return holder


def test_raster_reports_settle_times_and_errors_within_10_nm(
    server: Server, tmp_path: Path
) -> None:
    args = [sys.executable, str(EXAMPLES / "raster.py"), "--url", server.base_url]
    args += ["--start", "20", "--stop", "220", "--step", "100", "--passes", "2", "--json"]
    result = json.loads(run(args, tmp_path).stdout)
    targets = [m["target_um"] for m in result["moves"]]
    assert targets == [20.0, 120.0, 220.0, 120.0, 20.0]
    for m in result["moves"]:
        assert m["settled"] and 0 < m["settle_s"] < 5, m
        assert abs(m["final_error_nm"]) <= TOLERANCE_NM, m
    summary = result["summary"]
    assert summary["settled"] == summary["moves"] == 5
    assert summary["worst_abs_error_nm"] <= TOLERANCE_NM
    assert lease_holder(server) is None

    table = run(args[:-1], tmp_path).stdout
    assert "settle s" in table and "error nm" in table and "settled 5 of 5" in table


def test_plot_move_writes_a_png_of_the_recorded_move(server: Server, tmp_path: Path) -> None:
    out = tmp_path / "move.png"
    args = [sys.executable, str(EXAMPLES / "plot_move.py"), "--url", server.base_url]
    stdout = run([*args, "--target", "150", "--out", str(out)], tmp_path).stdout
    assert "samples" in stdout and "settled" in stdout
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert lease_holder(server) is None


def test_the_quickstart_script_moves_and_reports(server: Server, tmp_path: Path) -> None:
    stdout = run([sys.executable, str(EXAMPLES / "quickstart.py"), server.base_url], tmp_path)
    lines = stdout.stdout.splitlines()
    assert len(lines) == 4 and all("settled in" in line for line in lines[:3])
    assert lines[3].startswith("holding")
    assert abs(float(lines[3].split()[1]) - 100.005) <= TOLERANCE_NM * 1e-3
    source = (EXAMPLES / "quickstart.py").read_text().splitlines()
    code = [line for line in source[1:] if line.strip()]  # after the docstring, not blank
    assert len(code) <= 10, code


def test_the_curl_example_moves_and_downloads_the_run(server: Server, tmp_path: Path) -> None:
    if shutil.which("curl") is None:
        pytest.skip("curl is not installed")
    stdout = run(["bash", str(EXAMPLES / "curl.sh"), server.base_url, "60"], tmp_path).stdout
    assert stdout.count('"status":"settled"') == 2, stdout
    csv = (tmp_path / "move.csv").read_text().splitlines()
    assert csv[0].startswith("seq,t_s,target_um,position_um") and len(csv) > 100
    assert abs(float(csv[-1].split(",")[3]) - 59.95) <= TOLERANCE_NM * 1e-3
    assert lease_holder(server) is None


def test_the_curl_example_works_with_a_token(tmp_path: Path) -> None:
    """Reads and commands both carry the token, and the lease token goes with the commands."""
    if shutil.which("curl") is None:
        pytest.skip("curl is not installed")
    server = Server(tmp_path / "data", "--no-viser", "--token", "t0ken")
    try:
        script = ["bash", str(EXAMPLES / "curl.sh"), server.base_url, "30"]
        stdout = run(script, tmp_path, env={"PIEZO_CONSOLE_TOKEN": "t0ken"}).stdout
        assert stdout.count('"status":"settled"') == 2, stdout
        refused = subprocess.run(script, cwd=tmp_path, capture_output=True, text=True, check=False)
        assert refused.returncode != 0 and "401" in refused.stderr
    finally:
        server.terminate()


def test_the_xy_raster_settles_every_point_on_both_axes_and_draws_the_grid(
    tmp_path: Path,
) -> None:
    config = tmp_path / "console.toml"
    write_console_toml(config, 2)
    server = Server(tmp_path / "data", "--no-viser", "--config", str(config))
    try:
        picture = tmp_path / "raster_xy.png"
        args = [sys.executable, str(EXAMPLES / "raster_xy.py"), "--url", server.base_url]
        args += ["--cols", "3", "--rows", "2", "--low", "60", "--high", "300"]
        result = json.loads(run([*args, "--plot", str(picture), "--json"], tmp_path).stdout)
        assert [(p["x_um"], p["y_um"]) for p in result["points"]] == [
            (60.0, 60.0),
            (180.0, 60.0),
            (300.0, 60.0),
            (300.0, 300.0),
            (180.0, 300.0),
            (60.0, 300.0),
        ]
        summary = result["summary"]
        assert summary["settled"] == 6 and summary["worst_abs_error_nm"] <= TOLERANCE_NM
        assert 0.0 < summary["median_all_settled_s"] <= summary["worst_all_settled_s"] < 2.0
        assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and picture.stat().st_size > 10_000
        assert lease_holder(server) is None  # it gave control back
    finally:
        server.terminate()


def test_the_xy_raster_says_what_is_missing_on_a_one_axis_console(
    server: Server, tmp_path: Path
) -> None:
    args = [sys.executable, str(EXAMPLES / "raster_xy.py"), "--url", server.base_url]
    done = subprocess.run(
        args, cwd=tmp_path, capture_output=True, text=True, timeout=60, check=False
    )
    assert done.returncode == 2 and "no axis 'y'" in done.stderr, done.stderr
