"""`piezo-console bench store`: what the recorder's store costs and how fast a lab can ask it.

- **Bytes per recorded hour**: 1 kHz telemetry of real simulated moves (the switching
  controller, a move every 1.5 s), as today's Parquet and as the CSV the recorder wrote before.
- **Write throughput**: that telemetry appended by several axes at once as the recorder does
  (one batch per axis per 0.2 s pass, then sealed as Parquet at each run's end), as fast as it
  goes: samples per second, against the 1,000 per second per axis that recording needs, and
  the CPU it takes per second of recorded telemetry.
- **Queries**: an index of 100,000 finished moves (generated: seeded targets, outcomes and
  settle times over 30 days, several axes) and runs whose telemetry totals --telemetry-gb
  (copies of the recorded file), asked the questions of GET /moves and GET /runs; each the
  median and worst of several tries. Then retention taking the telemetry down by a tenth.
"""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from backend.runtime import runfiles
from backend.runtime.recorder import PERIOD_S, Recorder, Retention
from backend.runtime.store.queries import MAX_PAGE, MoveQuery, RunQuery
from backend.scenario.runner import random_targets, run_moves, warm_up

MOVE_WINDOW_S = 1.5
RUN_S = 30.0  # telemetry per generated run
TRIES = 15
MOVE_STATUSES = ("settled",) * 17 + ("stopped", "failed", "superseded")


def _telemetry(seconds: float) -> dict[str, np.ndarray]:
    warm_up()
    count = max(1, round(seconds / MOVE_WINDOW_S))
    result = run_moves("hybrid", random_targets(count, seed=3), MOVE_WINDOW_S, seed=3)
    cols = dict(result.telemetry.columns)
    cols["seq"] = np.arange(len(cols["t_s"]), dtype=np.int64)
    return cols


def _sizes(cols: dict[str, np.ndarray], work: Path) -> dict[str, float]:
    folder = work / "size"
    folder.mkdir()
    n = len(cols["seq"])
    journal = runfiles.Journal(folder)
    step = round(PERIOD_S * 1000)
    for start in range(0, n, step):
        journal.append(cols, start, min(n, start + step))
    journal.close()
    stream_bytes = (folder / runfiles.STREAM).stat().st_size
    runfiles.seal(folder)
    parquet = (folder / runfiles.PARQUET).stat().st_size
    csv = sum(len(chunk) for chunk in runfiles.csv_chunks(folder))
    hours = n / 1000 / 3600
    return {
        "seconds_recorded": n / 1000,
        "parquet_mb_per_hour": parquet / hours / 1e6,
        "csv_mb_per_hour": csv / hours / 1e6,
        "stream_mb_per_hour": stream_bytes / hours / 1e6,
        "csv_over_parquet": csv / parquet,
    }


def _throughput(cols: dict[str, np.ndarray], work: Path, axes: int) -> dict[str, float]:
    """Each axis's runs of RUN_S, a batch per pass, round robin, as fast as it goes."""
    n = len(cols["seq"])
    step = round(PERIOD_S * 1000)
    per_run = round(RUN_S * 1000)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    written = 0
    for run in range(max(1, n // per_run)):
        journals = []
        for a in range(axes):
            folder = work / "write" / f"{a}-{run}"
            folder.mkdir(parents=True)
            journals.append(runfiles.Journal(folder))
        for start in range(run * per_run, (run + 1) * per_run, step):
            end = min(n, start + step)
            for journal in journals:
                journal.append(cols, start, end)
                written += end - start
        for journal in journals:
            journal.close()
            runfiles.seal(journal.path.parent)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    return {
        "axes": axes,
        "samples_per_s": written / wall,
        "times_realtime": written / wall / (1000 * axes),
        "cpu_ms_per_axis_second": cpu / (written / 1000) * 1e3,
    }


def _timed(ask: Any) -> dict[str, float]:
    times = []
    rows = 0
    for _ in range(TRIES):
        t0 = time.perf_counter()
        rows = len(ask())
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(times), "max_ms": max(times), "rows": rows}


def _index(
    recorder: Recorder, moves: int, parquet: Path, samples: int, telemetry_bytes: float
) -> float:
    """moves generated finished moves, and runs (copies of parquet, of samples each) up to
    telemetry_bytes."""
    rng = np.random.default_rng(11)
    day0 = time.time() - 30 * 86_400
    store = recorder.store
    t0 = time.perf_counter()
    with store.batch():
        for i in range(moves):
            settle = float(rng.gamma(4.0, 0.05))
            status = MOVE_STATUSES[int(rng.integers(len(MOVE_STATUSES)))]
            target = float(np.round(rng.uniform(0.0, 480.0), 1))
            metrics = {"settle_s": settle, "final_error_nm": float(rng.normal(0, 3))}
            move = {
                "move_id": f"{i:06d}-{i & 0xFFFFFF:06x}",
                "axis": "xyz"[i % 3],
                "status": status,
                "target_um": target,
                "start_um": 100.0,
                "client": f"script-{i % 7}",
                "reason": None,
                "metrics": metrics if status == "settled" else None,
            }
            store.move_finished(move, received_wall=day0 + i * (30 * 86_400 / moves))
    size = parquet.stat().st_size
    runs = max(1, round(telemetry_bytes / size))
    for k in range(runs):
        run_id = time.strftime("%Y%m%d-%H%M%S", time.gmtime(day0 + k)) + f"-{k:06d}"
        folder = recorder.runs_dir / run_id
        folder.mkdir()
        shutil.copyfile(parquet, folder / runfiles.PARQUET)
        started = day0 + k * (30 * 86_400 / runs)
        with store.batch():
            store.run_started(
                {
                    "run_id": run_id,
                    "axis": "xyz"[k % 3],
                    "started_wall": started,
                    "started_stage_s": 0.0,
                    "first_seq": 0,
                    "samples": 0,
                }
            )
            store.run_sealed(run_id, size)
            store.run_ended(run_id, started + samples / 1000, samples)
    return time.perf_counter() - t0


def run_bench(axes: int = 3, moves: int = 100_000, telemetry_gb: float = 1.0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-store-") as tmp:
        work = Path(tmp)
        cols = _telemetry(max(RUN_S, 60.0))
        sizes = _sizes(cols, work)
        throughput = _throughput(cols, work, axes)
        data = work / "data"
        recorder = Recorder(data)
        parquet = work / "size" / runfiles.PARQUET
        build_s = _index(recorder, moves, parquet, len(cols["seq"]), telemetry_gb * 1e9)
        now = time.time()
        week = now - 7 * 86_400
        lab = MoveQuery(target_min_um=399.5, target_max_um=400.5, settle_min_s=0.3, since_wall=week)
        queries = {
            "moves to 400 um last week over 0.3 s": lambda: recorder.moves(lab),
            "moves that failed (one page)": lambda: recorder.moves(MoveQuery(status="failed")),
            "moves of axis y in one day (full page)": lambda: recorder.moves(
                MoveQuery(axis="y", since_wall=week, until_wall=week + 86_400, limit=MAX_PAGE)
            ),
            "moves settled under 0.1 s (full page)": lambda: recorder.moves(
                MoveQuery(settle_max_s=0.1, limit=MAX_PAGE)
            ),
            "moves, page at offset 90,000": lambda: recorder.moves(
                MoveQuery(limit=100, offset=90_000)
            ),
            "runs of the last week": lambda: recorder.runs(RunQuery(since_wall=week)),
            "runs, complete, one page": lambda: recorder.runs(
                RunQuery(status="complete", limit=100)
            ),
        }
        timed = {name: _timed(ask) for name, ask in queries.items()}
        kept = recorder.store.telemetry_bytes()
        recorder.set_retention(Retention(max_bytes=round(kept * 0.9)))
        t0 = time.perf_counter()
        dropped = recorder.apply_retention()
        retention_s = time.perf_counter() - t0
        db_bytes = sum(
            p.stat().st_size for p in data.iterdir() if p.name.startswith("console.sqlite3")
        )
        return {
            "sizes": sizes,
            "throughput": throughput,
            "index": {
                "moves": recorder.store.counts()["moves"],
                "runs": recorder.store.counts()["runs"],
                "telemetry_gb": kept / 1e9,
                "database_mb": db_bytes / 1e6,
                "build_s": build_s,
            },
            "queries": timed,
            "slowest_query_ms": max(q["max_ms"] for q in timed.values()),
            "retention": {
                "runs_dropped": len(dropped),
                "seconds": retention_s,
                "telemetry_gb_after": recorder.store.telemetry_bytes() / 1e9,
            },
            "cpu_count": os.cpu_count(),
        }


def format_table(r: dict[str, Any]) -> str:
    s, w, i = r["sizes"], r["throughput"], r["index"]
    lines = [
        f"telemetry of {s['seconds_recorded']:.0f} s of simulated moves "
        f"(1 kHz, {len(runfiles.COLUMNS)} columns):",
        f"  Parquet {s['parquet_mb_per_hour']:.1f} MB per recorded hour; the CSV before: "
        f"{s['csv_mb_per_hour']:.1f} MB ({s['csv_over_parquet']:.1f}x); the stream while "
        f"recording: {s['stream_mb_per_hour']:.1f} MB",
        f"write: {w['axes']} axes at once, {w['samples_per_s']:,.0f} samples/s "
        f"({w['times_realtime']:.0f}x what recording needs), "
        f"{w['cpu_ms_per_axis_second']:.2f} ms of CPU per axis-second recorded",
        f"index: {i['moves']:,} moves, {i['runs']:,} runs, {i['telemetry_gb']:.2f} GB of "
        f"telemetry, database {i['database_mb']:.1f} MB (built in {i['build_s']:.0f} s)",
        f"queries (median / worst of {TRIES}):",
    ]
    for name, q in r["queries"].items():
        lines.append(
            f"  {name:<40} {q['median_ms']:7.2f} ms / {q['max_ms']:7.2f} ms  ({q['rows']} rows)"
        )
    lines.append(f"  slowest: {r['slowest_query_ms']:.2f} ms  [issue: under 50 ms]")
    t = r["retention"]
    lines.append(
        f"retention to 90 %: {t['runs_dropped']} runs' telemetry dropped in {t['seconds']:.2f} s,"
        f" {t['telemetry_gb_after']:.2f} GB kept"
    )
    return "\n".join(lines)
