"""A run's telemetry on disk: a stream cut by a crash keeps every whole batch, sealing makes one
Parquet file with the same samples, the CSV users download reads as it always did, and
retention drops the oldest runs' telemetry first, keeping the index."""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from backend.records import MODE_LABELS, TELEMETRY, Mode
from backend.runtime import runfiles
from backend.runtime.recorder import Recorder, Retention


def _samples(n: int, first_seq: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    cols: dict[str, np.ndarray] = {"seq": np.arange(first_seq, first_seq + n, dtype=np.int64)}
    for c in TELEMETRY:
        if c.name == "mode":
            cols[c.name] = rng.integers(0, len(MODE_LABELS), n).astype(np.int8)
        else:
            cols[c.name] = rng.normal(100.0, 50.0, n)
    cols["t_s"] = cols["seq"] * 1e-3
    cols["true_position_um"][::7] = np.nan  # a board has no truth
    return cols


def _old_csv_row(cols: dict[str, np.ndarray], i: int) -> str:
    """How the recorder wrote a row before Parquet (users' scripts parse this)."""
    fields = [str(int(cols["seq"][i]))]
    for c in TELEMETRY:
        if c.name == "mode":
            fields.append(Mode.from_code(int(cols["mode"][i])).value)
        else:
            fields.append(f"{cols[c.name][i]:.{c.decimals}f}")
    return ",".join(fields)


def test_a_stream_cut_mid_batch_keeps_every_whole_batch(tmp_path: Path) -> None:
    cols = _samples(1000)
    journal = runfiles.Journal(tmp_path)
    for start in range(0, 1000, 200):  # five passes of the recorder
        journal.append(cols, start, start + 200)
    stream = tmp_path / runfiles.STREAM
    whole = stream.read_bytes()
    journal.close()
    stream.write_bytes(whole[: len(whole) - 500])  # killed while writing the fifth batch
    got = runfiles.columns(tmp_path)
    assert got["seq"].tolist() == list(range(800))
    assert np.array_equal(got["position_um"], cols["position_um"][:800])


def test_sealing_writes_one_parquet_file_with_the_same_samples(tmp_path: Path) -> None:
    cols = _samples(3000, first_seq=12_345)
    journal = runfiles.Journal(tmp_path)
    for start in range(0, 3000, 250):
        journal.append(cols, start, start + 250)
    journal.close()
    assert runfiles.seal(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [runfiles.PARQUET]
    assert not runfiles.seal(tmp_path)  # once
    table = pq.read_table(tmp_path / runfiles.PARQUET)
    assert table.num_rows == 3000
    assert table.schema.field("coil_current_a").metadata == {b"unit": b"A"}
    got = runfiles.columns(tmp_path)
    for name in runfiles.COLUMNS:
        assert np.array_equal(got[name], cols[name], equal_nan=True), name


def test_the_csv_reads_as_the_recorder_wrote_it_before(tmp_path: Path) -> None:
    n = runfiles.CSV_ROWS + 17  # more than one chunk
    cols = _samples(n)
    journal = runfiles.Journal(tmp_path)
    journal.append(cols, 0, n)
    journal.close()
    runfiles.seal(tmp_path)
    text = b"".join(runfiles.csv_chunks(tmp_path)).decode()
    lines = text.split("\n")
    assert lines[0] == ",".join(runfiles.COLUMNS) and lines[-1] == ""
    assert lines[1:-1] == [_old_csv_row(cols, i) for i in range(n)]


def test_a_run_from_before_parquet_is_served_from_its_own_csv(tmp_path: Path) -> None:
    cols = _samples(50)
    header = ",".join(runfiles.COLUMNS)
    body = "\n".join(_old_csv_row(cols, i) for i in range(50))
    (tmp_path / runfiles.LEGACY_CSV).write_text(f"{header}\n{body}\n49,0.0", encoding="utf-8")
    text = b"".join(runfiles.csv_chunks(tmp_path)).decode()
    assert text == f"{header}\n{body}\n"  # up to the last whole row
    got = runfiles.columns(tmp_path)
    assert got["mode"].tolist() == cols["mode"].tolist()
    assert np.allclose(got["position_um"], cols["position_um"], atol=1e-5)
    arrays = np.load(io.BytesIO(runfiles.npz_bytes(tmp_path)))
    assert arrays["seq"].tolist() == list(range(50))
    table = pq.read_table(io.BytesIO(runfiles.parquet_bytes(tmp_path)))
    assert table.num_rows == 50


def _recorded(recorder: Recorder, run_id: str, ended_wall: float, n: int) -> int:
    folder = recorder.runs_dir / run_id
    folder.mkdir(parents=True)
    run = {"run_id": run_id, "axis": "x", "started_wall": ended_wall - 1.0}
    recorder.store.run_started({**run, "started_stage_s": 0.0, "first_seq": 0, "samples": 0})
    journal = runfiles.Journal(folder)
    journal.append(_samples(n), 0, n)
    journal.close()
    runfiles.seal(folder)
    size = runfiles.size_bytes(folder)
    recorder.store.run_sealed(run_id, size)
    recorder.store.run_ended(run_id, ended_wall, n)
    return size


def test_retention_drops_the_oldest_telemetry_first_and_keeps_the_index(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path)
    now = time.time()
    sizes = [_recorded(recorder, f"20261217-10000{k}-00{k}", now - 100 + k, 5000) for k in range(4)]
    recorder.store.move_finished(
        {"move_id": "0001-aaaaaa", "axis": "x", "status": "settled", "target_um": 10.0},
        received_wall=now - 100,
    )
    assert recorder.apply_retention() == []  # no limits: nothing dropped
    recorder.set_retention(Retention(max_bytes=sizes[2] + sizes[3]))
    dropped = recorder.apply_retention()
    assert dropped == ["20261217-100000-000", "20261217-100001-001"]
    runs = recorder.runs()
    assert [r["dropped_wall"] is not None for r in runs] == [True, True, False, False]
    assert [r["bytes"] for r in runs] == [0, 0, sizes[2], sizes[3]]
    assert not (tmp_path / "runs" / dropped[0]).exists()
    assert recorder.telemetry_bytes() == sizes[2] + sizes[3]
    assert len(recorder.moves()) == 1  # the index of moves stays
    # An age limit: runs that ended before it go too, whatever their size.
    recorder.set_retention(Retention(max_age_s=97.5))
    assert recorder.apply_retention() == ["20261217-100002-002"]
    assert runfiles.columns(tmp_path / "runs" / "20261217-100003-003")["seq"].size == 5000


def test_a_run_a_crash_left_as_a_stream_is_sealed_at_the_next_start(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path)
    folder = recorder.runs_dir / "20261217-110000-001"
    folder.mkdir()
    recorder.store.run_started(
        {
            "run_id": folder.name,
            "axis": "x",
            "started_wall": time.time(),
            "started_stage_s": 0.0,
            "first_seq": 0,
            "samples": 0,
        }
    )
    journal = runfiles.Journal(folder)
    journal.append(_samples(700), 0, 700)
    as_killed = journal.path.read_bytes()  # what a kill leaves: no end of stream
    journal.close()
    journal.path.write_bytes(as_killed)
    after = Recorder(tmp_path)
    (run,) = after.runs()
    assert run["status"] == "interrupted" and run["bytes"] > 0
    assert sorted(p.name for p in folder.iterdir()) == [runfiles.PARQUET]
    assert runfiles.columns(folder)["seq"].size == 700
