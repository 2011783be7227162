"""A run's 1 kHz telemetry on disk: an Arrow stream while it records, Parquet once it ends.

- While the run records, each recorder pass appends one record batch to `telemetry.arrows`
  (the Arrow IPC stream format) and flushes it. A stream cut short by a crash is still readable
  up to its last whole batch, so a killed server loses at most the pass it was writing.
- When the run ends (or, for a run a crash interrupted, when the console next starts), the
  stream is rewritten as `telemetry.parquet` (zstd, one file) and removed.
- Runs recorded before Parquet keep their `telemetry.csv`, which is served as it is.

Whatever the file, a reader gets the same columns (`columns`), and the same CSV (`csv_chunks`)
and numpy (`npz_bytes`) a user downloads.
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from pyarrow import ipc

from backend.records import MODE_LABELS, TELEMETRY, TELEMETRY_NAMES

STREAM = "telemetry.arrows"
PARQUET = "telemetry.parquet"
LEGACY_CSV = "telemetry.csv"
COLUMNS = ("seq", *TELEMETRY_NAMES)
SCHEMA = pa.schema(
    [pa.field("seq", pa.int64())]
    + [
        pa.field(c.name, pa.int8() if c.name == "mode" else pa.float64(), metadata={"unit": c.unit})
        for c in TELEMETRY
    ]
)
CSV_ROWS = 20_000  # rows formatted at a time when a run is sent as CSV


class Journal:
    """The stream of a run that records: one batch per append, flushed."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / STREAM
        self._sink = self.path.open("wb")
        self._writer = ipc.new_stream(self._sink, SCHEMA)

    def append(self, cols: dict[str, np.ndarray], start: int, end: int) -> None:
        arrays = [pa.array(cols[name][start:end], type=SCHEMA.field(name).type) for name in COLUMNS]
        self._writer.write_batch(pa.record_batch(arrays, schema=SCHEMA))
        self._sink.flush()

    def close(self) -> None:
        self._writer.close()
        self._sink.close()


def _read_stream(path: Path) -> pa.Table:
    """Every whole batch of a stream, also of one a crash cut short."""
    batches = []
    with path.open("rb") as f:
        try:
            reader = ipc.open_stream(f)
        except pa.ArrowInvalid:  # not even the schema was written
            return SCHEMA.empty_table()
        while True:
            try:
                batches.append(reader.read_next_batch())
            except StopIteration:
                break
            except (pa.ArrowInvalid, OSError):  # the batch the crash cut
                break
    return pa.Table.from_batches(batches, schema=SCHEMA)


def seal(folder: Path) -> bool:
    """The stream rewritten as Parquet (written aside, then renamed), and removed. False when
    the run has no stream (already sealed, or a run from before Parquet)."""
    stream = folder / STREAM
    if not stream.exists():
        return False
    table = _read_stream(stream)
    tmp = folder / (PARQUET + ".tmp")
    pq.write_table(table, tmp, compression="zstd", use_dictionary=["mode"])
    os.replace(tmp, folder / PARQUET)
    stream.unlink()
    return True


def file_of(folder: Path) -> Path | None:
    """The run's telemetry file, whichever form it is in; None when there is none."""
    for name in (PARQUET, STREAM, LEGACY_CSV):
        path = folder / name
        if path.exists():
            return path
    return None


def columns(folder: Path) -> dict[str, np.ndarray]:
    """The run's telemetry, one numpy array per column (`mode` as its code). FileNotFoundError
    when the run has none."""
    path = file_of(folder)
    if path is None:
        raise FileNotFoundError(folder / PARQUET)
    if path.name == LEGACY_CSV:
        return _legacy_columns(path)
    try:
        table = pq.read_table(path) if path.name == PARQUET else _read_stream(path)
    except FileNotFoundError:  # sealed between the look and the read
        return columns(folder)
    return {name: table.column(name).to_numpy() for name in COLUMNS}


def _legacy_columns(path: Path) -> dict[str, np.ndarray]:
    codes = {label: i for i, label in enumerate(MODE_LABELS)}
    with path.open(encoding="utf-8") as f:
        header = f.readline().strip().split(",")
        rows = [line.rstrip("\n").split(",") for line in f if line.endswith("\n")]
    out: dict[str, np.ndarray] = {}
    for i, name in enumerate(header):
        values = [row[i] for row in rows]
        if name == "mode":
            out[name] = np.array([codes[v] for v in values], dtype=np.int8)
        elif name == "seq":
            out[name] = np.array(values, dtype=np.int64)
        else:
            out[name] = np.array(values, dtype=np.float64)
    for name in COLUMNS:  # a column an older version did not write
        if name not in out:
            out[name] = np.full(len(rows), np.nan)
    return out


def csv_chunks(folder: Path) -> Iterator[bytes]:
    """The run as CSV: a header, then one row per sample with each column's decimals and the
    mode by name. A run from before Parquet: its own CSV, up to its last whole row."""
    path = file_of(folder)
    if path is not None and path.name == LEGACY_CSV:
        yield from _whole_rows(path)
        return
    cols = columns(folder)
    yield (",".join(COLUMNS) + "\n").encode()
    labels = np.array(MODE_LABELS)
    n = len(cols["seq"])
    for start in range(0, n, CSV_ROWS):
        end = min(n, start + CSV_ROWS)
        fields = [cols["seq"][start:end].astype(str)]
        for c in TELEMETRY:
            values = cols[c.name][start:end]
            if c.name == "mode":
                fields.append(labels[values.astype(np.intp)])
            else:
                fields.append(np.char.mod(f"%.{c.decimals}f", values))
        rows = fields[0]
        for column in fields[1:]:
            rows = np.char.add(np.char.add(rows, ","), column)
        yield ("\n".join(rows.tolist()) + "\n").encode()


def _whole_rows(path: Path, chunk: int = 256 * 1024) -> Iterator[bytes]:
    """The file up to its last whole row (a run an older version was recording when it was
    killed may end mid-row), in chunks."""
    with path.open("rb") as f:
        size = f.seek(0, os.SEEK_END)
        f.seek(max(0, size - chunk))
        tail = f.read()
        left = size - len(tail) + tail.rfind(b"\n") + 1
        f.seek(0)
        while left > 0:
            data = f.read(min(chunk, left))
            if not data:
                return
            left -= len(data)
            yield data


def parquet_bytes(folder: Path) -> bytes:
    """The run as Parquet: its file once sealed; while it records, what is written so far."""
    path = file_of(folder)
    if path is not None and path.name == PARQUET:
        try:
            return path.read_bytes()
        except FileNotFoundError:
            pass
    cols = columns(folder)
    table = pa.table({name: cols[name] for name in COLUMNS}, schema=SCHEMA)
    buffer = io.BytesIO()
    pq.write_table(table, buffer, compression="zstd")
    return buffer.getvalue()


def npz_bytes(folder: Path) -> bytes:
    """The run as a numpy .npz: one array per column, `mode` as its code, `mode_labels` the
    names of the codes."""
    arrays: dict[str, Any] = {**columns(folder), "mode_labels": np.array(MODE_LABELS)}
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def remove(folder: Path) -> None:
    """The run's telemetry, in whichever form, and its folder."""
    for name in (PARQUET, PARQUET + ".tmp", STREAM, LEGACY_CSV, "meta.json"):
        (folder / name).unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # something of the user's in it: left alone
        folder.rmdir()


def size_bytes(folder: Path) -> int:
    path = file_of(folder)
    try:
        return path.stat().st_size if path is not None else 0
    except FileNotFoundError:
        return 0
