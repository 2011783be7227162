"""The recorder: every motion of every axis at 1 kHz into the data directory, and the metrics
of finished moves."""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from backend.records import TELEMETRY, TELEMETRY_NAMES, Mode
from backend.runtime.axis import MoveRecord
from backend.runtime.metrics import move_metrics
from backend.runtime.store import MoveQuery, RunQuery, Store
from backend.runtime.telemetry import TelemetryRing

COLUMNS = ("seq", *TELEMETRY_NAMES)
ACTIVE = {m.code for m in Mode if m.moving}
TAIL_SAMPLES = 1000
PERIOD_S = 0.2


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2), encoding="utf-8")
    tmp.replace(path)


class _Stream:
    """One axis's telemetry into runs: a run starts when the axis starts moving and ends one
    second after it is back at rest (holding, idle, fault or e-stop)."""

    def __init__(self, recorder: Recorder, axis: str, ring: TelemetryRing) -> None:
        self.recorder = recorder
        self.axis = axis
        self.ring = ring
        self.next_seq = ring.next_seq
        self.run: dict[str, Any] | None = None
        self.file: Any = None
        self.rest = 0
        self.tolerance_m = 10e-9

    def step(self) -> None:
        first, cols = self.ring.read(self.next_seq)
        if first > self.next_seq:
            self.recorder.lost_samples += first - self.next_seq
        if len(cols["seq"]):
            self.next_seq = int(cols["seq"][-1]) + 1
            self._record(cols)
            if self.run is not None:
                self.recorder.store.run_written(self.run["run_id"], self.run["samples"])

    def _record(self, cols: dict[str, np.ndarray]) -> None:
        modes = cols["mode"]
        start = 0
        n = len(modes)
        while start < n:
            if self.run is None:
                active = np.flatnonzero(np.isin(modes[start:], list(ACTIVE)))
                if active.size == 0:
                    return
                start += int(active[0])
                self._begin(float(cols["t_s"][start]), int(cols["seq"][start]))
            # Write until the stage has been at rest for TAIL_SAMPLES.
            end = start
            while end < n:
                if modes[end] in ACTIVE:
                    self.rest = 0
                else:
                    self.rest += 1
                    if self.rest >= TAIL_SAMPLES:
                        end += 1
                        break
                end += 1
            self._write(cols, start, end)
            if self.rest >= TAIL_SAMPLES:
                self.end()
            start = end

    def _begin(self, t_s: float, seq: int) -> None:
        run_id = self.recorder.new_run_id()
        folder = self.recorder.runs_dir / run_id
        folder.mkdir(parents=True, exist_ok=True)
        self.run = {
            "run_id": run_id,
            "axis": self.axis,
            "started_wall": time.time(),
            "started_stage_s": t_s,
            "first_seq": seq,
            "ended_wall": None,
            "samples": 0,
        }
        _write_json(folder / "meta.json", self.run)
        self.recorder.store.run_started(self.run)
        self.file = (folder / "telemetry.csv").open("a", encoding="utf-8", newline="")
        self.file.write(",".join(COLUMNS) + "\n")
        self.rest = 0

    def _write(self, cols: dict[str, np.ndarray], start: int, end: int) -> None:
        if self.file is None or end <= start:
            return
        rows = []
        for i in range(start, end):
            fields = [str(int(cols["seq"][i]))]
            for column in TELEMETRY:
                if column.name == "mode":
                    fields.append(Mode.from_code(int(cols["mode"][i])).value)
                else:
                    fields.append(f"{cols[column.name][i]:.{column.decimals}f}")
            rows.append(",".join(fields) + "\n")
        self.file.write("".join(rows))
        self.file.flush()
        assert self.run is not None
        self.run["samples"] += end - start

    def end(self) -> None:
        if self.run is None:
            return
        if self.file is not None:
            self.file.close()
            self.file = None
        self.run["ended_wall"] = time.time()
        _write_json(self.recorder.runs_dir / self.run["run_id"] / "meta.json", self.run)
        self.recorder.store.run_ended(
            self.run["run_id"], self.run["ended_wall"], self.run["samples"]
        )
        self.run = None


class Recorder:
    """Every motion of every axis at 1 kHz into the data directory, and the metrics of finished
    moves. Runs in its own thread, a few times a second: it copies new samples out of each
    axis's ring and appends them to that axis's open run, flushed each pass, so a crash loses
    well under a second. Each run has a folder (meta.json, telemetry.csv) and a row in the
    index (backend.runtime.store), as has every finished move with its metrics."""

    def __init__(self, data_dir: Path) -> None:
        self.runs_dir = data_dir / "runs"
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.store = Store(data_dir)
        self._streams: dict[str, _Stream] = {}
        self._finished: queue.SimpleQueue[MoveRecord] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="recorder", daemon=True)
        self._counter = 0
        self.lost_samples = 0

    def add_axis(self, axis: str, ring: TelemetryRing) -> None:
        self._streams[axis] = _Stream(self, axis, ring)

    def set_tolerance(self, axis: str, tolerance_m: float) -> None:
        self._streams[axis].tolerance_m = tolerance_m

    def new_run_id(self) -> str:
        self._counter += 1
        return time.strftime("%Y%m%d-%H%M%S") + f"-{self._counter:03d}"

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Write what is left and close the open runs."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        self._pass()
        for stream in self._streams.values():
            stream.end()

    def runs(self, query: RunQuery | None = None) -> list[dict[str, Any]]:
        """The runs the query asks for (all, by default), oldest first: "recording" while
        they are (with the samples written so far), "complete", or "interrupted"."""
        runs = self.store.runs(query or RunQuery())
        for run in runs:
            csv = self.runs_dir / run["run_id"] / "telemetry.csv"
            run["bytes"] = csv.stat().st_size if csv.exists() else 0
        return runs

    def moves(self, query: MoveQuery | None = None) -> list[dict[str, Any]]:
        """Finished moves with their metrics, oldest first."""
        return self.store.moves(query or MoveQuery())

    def move_finished(self, move: MoveRecord) -> None:
        """Called from an axis's event pump; the metrics are computed here, off that thread."""
        self._finished.put(move)

    def _loop(self) -> None:
        while not self._stop.wait(PERIOD_S):
            self._pass()

    def _pass(self) -> None:
        for stream in self._streams.values():
            stream.step()
        while True:
            try:
                move = self._finished.get_nowait()
            except queue.Empty:
                break
            self._metrics(move)
            self.store.move_finished(move.as_dict(), move.received_wall)

    def _metrics(self, move: MoveRecord) -> None:
        stream = self._streams.get(move.axis)
        if stream is None or move.start_seq < 0 or move.end_seq <= move.start_seq:
            return
        tolerance = stream.tolerance_m
        first, cols = stream.ring.read(move.start_seq, move.end_seq - move.start_seq)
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
            tolerance,
        )
        d = m.as_dict()
        # A finished move's window ends when it is declared finished, so the 200 ms tail rule
        # of a scenario window does not apply; settle_s is the start of the final in-band run.
        if d["settle_s"] is None and move.status == "settled":
            err = np.abs(move.target_m - cols["position_um"] * 1e-6)
            bad = np.flatnonzero(err > tolerance * (1 + 1e-6))
            idx = 0 if bad.size == 0 else int(bad[-1]) + 1
            if idx < len(err):
                d["settle_s"] = float(cols["t_s"][idx] - cols["t_s"][0])
                d["settled"] = True
        move.metrics = {
            k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()
        }
