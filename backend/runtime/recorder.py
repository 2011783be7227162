"""The recorder: every motion at 1 kHz into the data directory, and the metrics of finished moves.

Runs in its own thread, a few times a second: it copies new samples out of the telemetry ring and
appends them to the open run's CSV, flushed each pass, so a crash loses well under a second. A run
starts when the stage starts moving and ends one second after it is back at rest (holding, idle,
fault or e-stop). Each run has a meta.json; a run whose meta has no end time was interrupted.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from backend.runtime.loop import MoveRecord
from backend.runtime.telemetry import MODE_INDEX, MODES, TelemetryRing
from backend.scenario.metrics import move_metrics

COLUMNS = (
    "seq",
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
)
ACTIVE = {MODE_INDEX[m] for m in ("rough", "precision", "jogging", "stopping")}
TAIL_SAMPLES = 1000
PERIOD_S = 0.2


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2), encoding="utf-8")
    tmp.replace(path)


class Recorder:
    def __init__(self, ring: TelemetryRing, data_dir: Path, tolerance_m: float = 10e-9) -> None:
        self.ring = ring
        self.runs_dir = data_dir / "runs"
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self._tolerance_m = tolerance_m
        self._next_seq = ring.next_seq
        self._run: dict[str, Any] | None = None
        self._file: Any = None
        self._rest = 0
        self._finished: queue.SimpleQueue[MoveRecord] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="recorder", daemon=True)
        self._counter = 0
        self.lost_samples = 0

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Write what is left and close the open run."""
        self._stop.set()
        self._thread.join(5.0)
        self._pass()
        self._end_run()

    def move_finished(self, move: MoveRecord) -> None:
        """Called from the control loop; the metrics are computed here, off the loop."""
        self._finished.put(move)

    def _loop(self) -> None:
        while not self._stop.wait(PERIOD_S):
            self._pass()

    def _pass(self) -> None:
        first, cols = self.ring.read(self._next_seq)
        if first > self._next_seq:
            self.lost_samples += first - self._next_seq
        n = len(cols["seq"])
        if n:
            self._next_seq = int(cols["seq"][-1]) + 1
            self._record(cols)
        while True:
            try:
                self._metrics(self._finished.get_nowait())
            except queue.Empty:
                break

    def _record(self, cols: dict[str, np.ndarray]) -> None:
        modes = cols["mode"]
        start = 0
        n = len(modes)
        while start < n:
            if self._run is None:
                active = np.flatnonzero(np.isin(modes[start:], list(ACTIVE)))
                if active.size == 0:
                    return
                start += int(active[0])
                self._begin_run(float(cols["t_s"][start]), int(cols["seq"][start]))
            # Write until the stage has been at rest for TAIL_SAMPLES.
            end = start
            while end < n:
                if modes[end] in ACTIVE:
                    self._rest = 0
                else:
                    self._rest += 1
                    if self._rest >= TAIL_SAMPLES:
                        end += 1
                        break
                end += 1
            self._write(cols, start, end)
            if self._rest >= TAIL_SAMPLES:
                self._end_run()
            start = end

    def _begin_run(self, t_s: float, seq: int) -> None:
        self._counter += 1
        run_id = time.strftime("%Y%m%d-%H%M%S") + f"-{self._counter:03d}"
        folder = self.runs_dir / run_id
        folder.mkdir(parents=True, exist_ok=True)
        self._run = {
            "run_id": run_id,
            "started_wall": time.time(),
            "started_stage_s": t_s,
            "first_seq": seq,
            "ended_wall": None,
            "samples": 0,
        }
        _write_json(folder / "meta.json", self._run)
        self._file = (folder / "telemetry.csv").open("a", encoding="utf-8", newline="")
        self._file.write(",".join(COLUMNS) + "\n")
        self._rest = 0

    def _write(self, cols: dict[str, np.ndarray], start: int, end: int) -> None:
        if self._file is None or end <= start:
            return
        rows = []
        for i in range(start, end):
            rows.append(
                f"{int(cols['seq'][i])},{cols['t_s'][i]:.6f},{cols['target_um'][i]:.5f},"
                f"{cols['position_um'][i]:.5f},{cols['true_position_um'][i]:.6f},"
                f"{cols['vcm_voltage_v'][i]:.5f},{cols['pzt_voltage_v'][i]:.3f},"
                f"{cols['coil_current_a'][i]:.4f},{MODES[int(cols['mode'][i])]},"
                f"{cols['u_eq_v'][i]:.5f},{cols['delta_u_v'][i]:.5f}\n"
            )
        self._file.write("".join(rows))
        self._file.flush()
        assert self._run is not None
        self._run["samples"] += end - start

    def _end_run(self) -> None:
        if self._run is None:
            return
        if self._file is not None:
            self._file.close()
            self._file = None
        self._run["ended_wall"] = time.time()
        _write_json(self.runs_dir / self._run["run_id"] / "meta.json", self._run)
        self._run = None

    def _metrics(self, move: MoveRecord) -> None:
        if move.start_seq < 0 or move.end_seq <= move.start_seq:
            return
        first, cols = self.ring.read(move.start_seq, move.end_seq - move.start_seq)
        if len(cols["t_s"]) < 2 or first != move.start_seq:
            move.metrics = None
            return
        true = cols["true_position_um"] * 1e-6
        if np.isnan(true).all():
            true = cols["position_um"] * 1e-6
        pulses = int(np.sum(np.diff((cols["pzt_voltage_v"] > 0).astype(int)) == 1))
        m = move_metrics(
            cols["t_s"],
            move.target_m,
            move.start_m,
            cols["position_um"] * 1e-6,
            true,
            pulses,
            self._tolerance_m,
        )
        d = m.as_dict()
        # A finished move's window ends when it is declared finished, so the 200 ms tail rule
        # of a scenario window does not apply; settle_s is the start of the final in-band run.
        if d["settle_s"] is None and move.status == "settled":
            err = np.abs(move.target_m - cols["position_um"] * 1e-6)
            bad = np.flatnonzero(err > self._tolerance_m * (1 + 1e-6))
            idx = 0 if bad.size == 0 else int(bad[-1]) + 1
            if idx < len(err):
                d["settle_s"] = float(cols["t_s"][idx] - cols["t_s"][0])
                d["settled"] = True
        move.metrics = {
            k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()
        }


def list_runs(data_dir: Path) -> list[dict[str, Any]]:
    runs = []
    for meta in sorted((data_dir / "runs").glob("*/meta.json")):
        try:
            info = json.loads(meta.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            continue
        info["status"] = "complete" if info.get("ended_wall") else "interrupted"
        csv = meta.parent / "telemetry.csv"
        info["bytes"] = csv.stat().st_size if csv.exists() else 0
        runs.append(info)
    return runs
