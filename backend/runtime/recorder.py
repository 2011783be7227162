"""The recorder: every motion of every axis at 1 kHz into the data directory, and the metrics
of finished moves."""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backend.records import Mode, MoveStatus
from backend.runtime import audit, runfiles
from backend.runtime.axis import MoveRecord
from backend.runtime.metrics import move_metrics
from backend.runtime.store import AuditQuery, MoveQuery, RunQuery, Store, StoreSpec
from backend.runtime.telemetry import TelemetryRing

ACTIVE = {m.code for m in Mode if m.moving}
TAIL_SAMPLES = 1000
PERIOD_S = 0.2
RETENTION_PERIOD_S = 5.0


class _Stream:
    """One axis's telemetry into runs: a run starts when the axis starts moving and ends one
    second after it is back at rest (holding, idle, fault or e-stop)."""

    def __init__(self, recorder: Recorder, axis: str, ring: TelemetryRing) -> None:
        self.recorder = recorder
        self.axis = axis
        self.ring = ring
        self.next_seq = ring.next_seq
        self.run: dict[str, Any] | None = None
        self.journal: runfiles.Journal | None = None
        self.last_run: tuple[str, int] | None = None  # the latest run's id and first sample
        self.rest = 0
        self.tolerance_m = 10e-9

    def run_of(self, end_seq: int) -> str | None:
        """The run that recorded a move that ended at end_seq: the latest, if it began before
        the move ended (a run begins at the move's first moving sample); None: none did."""
        last = self.last_run
        return last[0] if last is not None and 0 <= last[1] <= end_seq else None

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
        self.recorder.store.run_started(self.run)
        self.last_run = (run_id, seq)
        self.journal = runfiles.Journal(folder)
        self.rest = 0

    def _write(self, cols: dict[str, np.ndarray], start: int, end: int) -> None:
        if self.journal is None or end <= start:
            return
        self.journal.append(cols, start, end)
        assert self.run is not None
        self.run["samples"] += end - start

    def end(self) -> None:
        if self.run is None:
            return
        folder = self.recorder.runs_dir / self.run["run_id"]
        if self.journal is not None:
            self.journal.close()
            self.journal = None
            runfiles.seal(folder)
        self.recorder.store.run_sealed(self.run["run_id"], runfiles.size_bytes(folder))
        self.run["ended_wall"] = time.time()
        self.recorder.store.run_ended(
            self.run["run_id"], self.run["ended_wall"], self.run["samples"]
        )
        self.run = None


@dataclass(frozen=True, slots=True)
class Retention:
    """How much recorded telemetry is kept: None, no limit."""

    max_bytes: int | None = None
    max_age_s: float | None = None


class Recorder:
    """Every motion of every axis at 1 kHz into the data directory, and the metrics of finished
    moves. Runs in its own thread, a few times a second: it copies new samples out of each
    axis's ring and appends them to that axis's open run, flushed each pass, so a crash loses
    well under a second. Each run has a folder with its telemetry (backend.runtime.runfiles)
    and a row in the index (backend.runtime.store), as has every finished move with its
    metrics. Runs a crash left unsealed are sealed when the recorder is made."""

    def __init__(
        self, data_dir: Path, retention: Retention | None = None, store: StoreSpec | None = None
    ) -> None:
        self.runs_dir = data_dir / "runs"
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.audit_path = data_dir / audit.FILENAME
        spec = store or StoreSpec()
        self.store = Store(data_dir, spec.url, spec.console)
        self.store_errors = 0
        self.last_store_error: str | None = None
        self.retention = retention or Retention()
        self._retention_due = 0.0
        self.dropped_runs = 0
        for run in self.store.kept_runs():  # sealed now if a crash left it open; sized once
            folder = self.runs_dir / run["run_id"]
            if runfiles.seal(folder) or not run["bytes"]:
                self.store.run_sealed(run["run_id"], runfiles.size_bytes(folder))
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
        self.store.close()

    def runs(self, query: RunQuery | None = None) -> list[dict[str, Any]]:
        """The runs the query asks for (all, by default), oldest first: "recording" while
        they are (with the samples written so far), "complete", or "interrupted"."""
        runs = self.store.runs(query or RunQuery())
        for run in runs:
            if run["status"] == "recording":  # sized when sealed; until then, as it grows
                run["bytes"] = runfiles.size_bytes(self.runs_dir / run["run_id"])
        return runs

    def audit(self, query: AuditQuery | None = None) -> list[dict[str, Any]]:
        """Audit entries, oldest first (indexed a few times a second from the log)."""
        return self.store.audit(query or AuditQuery())

    def telemetry_bytes(self) -> int:
        """Bytes of telemetry kept on disk (runs recording included)."""
        kept = self.store.telemetry_bytes()
        for stream in self._streams.values():
            if stream.run is not None:
                kept += runfiles.size_bytes(self.runs_dir / stream.run["run_id"])
        return kept

    def moves(self, query: MoveQuery | None = None) -> list[dict[str, Any]]:
        """Finished moves with their metrics, oldest first."""
        return self.store.moves(query or MoveQuery())

    def move_finished(self, move: MoveRecord) -> None:
        """Called from an axis's event pump; the metrics are computed here, off that thread."""
        self._finished.put(move)

    def _loop(self) -> None:
        while not self._stop.wait(PERIOD_S):
            try:
                self._pass()
            except Exception as exc:  # the store unreachable (PostgreSQL restarted), disk full
                # The telemetry files keep being written; the index misses what this pass
                # wrote to it. Said once per kind of error, counted, and tried again.
                self.store_errors += 1
                text = f"{type(exc).__name__}: {exc}".strip()
                if text != self.last_store_error:
                    print(f"piezo-console: recorder: {text} (trying again)", file=sys.stderr)
                self.last_store_error = text
                self.store.forget_connection()

    def _pass(self) -> None:
        with self.store.batch():  # one commit per pass
            for stream in self._streams.values():
                stream.step()
            self.store.import_audit(self.audit_path)
            while True:
                try:
                    move = self._finished.get_nowait()
                except queue.Empty:
                    break
                self._metrics(move)
                owner = self._streams.get(move.axis)
                run_id = owner.run_of(move.end_seq) if owner is not None else None
                self.store.move_finished(move.as_dict(), move.received_wall, run_id)
        now = time.monotonic()
        if now >= self._retention_due:
            self._retention_due = now + RETENTION_PERIOD_S
            self.apply_retention()

    def set_retention(self, retention: Retention) -> None:
        self.retention = retention
        self._retention_due = 0.0  # at the next pass

    def apply_retention(self) -> list[str]:
        """The oldest finished runs' telemetry removed until what is kept is within the size
        limit and none is older than the age limit; their rows in the index, their moves and
        the audit log stay. Returns the runs dropped."""
        limit = self.retention
        if limit.max_bytes is None and limit.max_age_s is None:
            return []
        kept = self.store.telemetry_bytes()
        oldest_kept = time.time() - (limit.max_age_s if limit.max_age_s is not None else math.inf)
        dropped = []
        for run in self.store.kept_runs():
            too_big = limit.max_bytes is not None and kept > limit.max_bytes
            too_old = (run["ended_wall"] or run["started_wall"]) < oldest_kept
            if not (too_big or too_old):
                break  # oldest first: the rest are newer and fit
            runfiles.remove(self.runs_dir / run["run_id"])
            self.store.run_dropped(run["run_id"], time.time())
            kept -= run["bytes"]
            dropped.append(run["run_id"])
        self.dropped_runs += len(dropped)
        return dropped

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
        if d["settle_s"] is None and move.status is MoveStatus.SETTLED:
            err = np.abs(move.target_m - cols["position_um"] * 1e-6)
            bad = np.flatnonzero(err > tolerance * (1 + 1e-6))
            idx = 0 if bad.size == 0 else int(bad[-1]) + 1
            if idx < len(err):
                d["settle_s"] = float(cols["t_s"][idx] - cols["t_s"][0])
                d["settled"] = True
        move.metrics = {
            k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()
        }
