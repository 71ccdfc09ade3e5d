"""A sweep's results on disk: one Parquet part per finished chunk, merged into results.parquet.

A part is written to a temporary name and renamed when complete, so whatever stops the sweep
(Ctrl-C, a kill, a lost machine) leaves only whole parts behind. A row is keyed by its
scenario id (a hash of its inputs and of the code that computed it), so a resumed sweep runs
exactly the scenarios whose rows are missing, and a row of other inputs or other code is
never taken for this sweep's.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .file import Sweep

RESULTS = "results.parquet"
PARTS = "parts"
INPUT_TYPES = {"scenario_id": pa.string(), "plant_id": pa.string(), "law": pa.string(), "road": pa.string(),
               "seed": pa.int64(), "speed_kmh": pa.float64(), "duration_s": pa.float64(), "rate_hz": pa.float64()}


def _value_type(values: list) -> pa.DataType:
    """Column type of a swept key from all its values: numbers, per-corner lists, or text."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return pa.float64()
    if all(isinstance(v, list) for v in values):
        return pa.list_(pa.float64())
    return pa.string()


def _cast(value, kind: pa.DataType):
    if value is None:
        return None
    if kind == pa.float64():
        return float(value)
    if kind == pa.string():
        return str(value)
    return [float(v) for v in value]


class Store:
    """The results folder of one sweep."""

    def __init__(self, sweep: Sweep, out_dir: Path):
        self.sweep, self.dir = sweep, Path(out_dir)
        self.parts = self.dir / PARTS
        self.results = self.dir / RESULTS
        self.by_id = {s.id: s for s in sweep.scenarios}
        self.swept = {f"{group}.{k}": _value_type(v) for group in ("params", "calibration")
                      for k, v in getattr(sweep, group).items()}

    def has_results(self) -> bool:
        return bool(self._files())

    def _files(self) -> list[Path]:
        files = sorted(self.parts.glob("*.parquet")) if self.parts.is_dir() else []
        return ([self.results] if self.results.exists() else []) + files

    def done_ids(self) -> set[str]:
        """Ids of the rows already on disk (of this sweep or not)."""
        return {sid for path in self._files()
                for sid in read_table(path, ["scenario_id"]).column("scenario_id").to_pylist()}

    def table(self, ids: list[str], rows: list[dict]) -> pa.Table:
        """Rows as a table: the scenario's inputs, then its duration and metrics."""
        scenarios = [self.by_id[i] for i in ids]
        inputs = {"scenario_id": ids, "plant_id": [s.plant_id for s in scenarios],
                  "law": [s.law for s in scenarios], "road": [s.road for s in scenarios],
                  "seed": [s.seed for s in scenarios], "speed_kmh": [s.speed_kmh for s in scenarios],
                  "duration_s": [r["duration_s"] for r in rows],
                  "rate_hz": [None if s.calibration is None else self.sweep.rate_hz for s in scenarios]}
        columns = {name: _array(values, INPUT_TYPES[name]) for name, values in inputs.items()}
        for name, kind in self.swept.items():
            group, _, key = name.partition(".")  # params_values or calibration_values of each scenario
            columns[name] = _array([_cast(dict(getattr(s, f"{group}_values")).get(key), kind) for s in scenarios], kind)
        metrics = [name for name in rows[0] if name != "duration_s"]
        return pa.table({**columns, **{name: _array([r[name] for r in rows], pa.float64()) for name in metrics}})

    def write_part(self, ids: list[str], rows: list[dict]) -> None:
        """One finished chunk, atomically (a temporary name, renamed when whole)."""
        self.parts.mkdir(parents=True, exist_ok=True)
        _write_atomic(self.table(ids, rows), self.parts / f"part-{ids[0]}.parquet", compression="none")

    def merge(self) -> tuple[pa.Table, int]:
        """results.parquet from every row on disk that belongs to this sweep, in grid order; the
        parts are removed once merged. Returns the table and how many rows on disk were dropped
        (computed for other inputs or by other code)."""
        tables, dropped = [], 0
        for path in self._files():
            t = read_table(path)
            keep = [i for i, sid in enumerate(t.column("scenario_id").to_pylist()) if sid in self.by_id]
            dropped += t.num_rows - len(keep)
            if keep:
                tables.append(t if len(keep) == t.num_rows else take(t, keep))
        if tables:
            merged = pa.concat_tables(tables, promote_options="permissive")
            order: dict[int, int] = {}  # grid index -> the first row of that scenario
            for i, sid in enumerate(merged.column("scenario_id").to_pylist()):
                order.setdefault(self.by_id[sid].index, i)
            merged = take(merged, [order[k] for k in sorted(order)])
            _write_atomic(merged, self.results)
        else:
            merged = None
            self.results.unlink(missing_ok=True)  # nothing on disk belongs to this sweep
        for path in self._files():
            if path != self.results:
                path.unlink()
        for leftover in self.parts.glob("*.tmp") if self.parts.is_dir() else []:
            leftover.unlink()
        if self.parts.is_dir() and not any(self.parts.iterdir()):
            self.parts.rmdir()
        return merged, dropped


def _array(values: list, kind: pa.DataType) -> pa.Array:
    """The column of a list of values (None: null), from its buffers: pa.array first asks whether its
    input is pandas's, importing pandas (1-2 s of a small sweep). Lists (per-corner keys) by pa.array."""
    n = len(values)
    valid = np.array([v is not None for v in values], dtype=bool)
    nulls = n - int(np.count_nonzero(valid))
    bitmap = pa.py_buffer(np.packbits(valid, bitorder="little")) if nulls else None
    if kind == pa.string():
        data = [b"" if v is None else v.encode() for v in values]
        offsets = np.zeros(n + 1, dtype=np.int32)
        np.cumsum([len(d) for d in data], out=offsets[1:])
        return pa.Array.from_buffers(kind, n, [bitmap, pa.py_buffer(offsets), pa.py_buffer(b"".join(data))], nulls)
    if kind in (pa.float64(), pa.int64()):
        numbers = np.array([0 if v is None else v for v in values], dtype=np.float64 if kind == pa.float64() else np.int64)
        return pa.Array.from_buffers(kind, n, [bitmap, pa.py_buffer(numbers)], nulls)
    return pa.array(values, type=kind)


def take(table: pa.Table, rows: list[int]) -> pa.Table:
    """table.take(rows), numbers from their buffers and text through _array: Table.take imports
    pyarrow.compute (0.05 s, a third of a 1,000-row merge) and pa.array pandas (see _array)."""
    index = np.asarray(rows, dtype=np.int64)
    columns = []
    for name in table.column_names:
        column = table.column(name).combine_chunks()
        if column.type in (pa.float64(), pa.int64()) and len(column):
            columns.append(_take_numbers(column, index))
        else:
            values = column.to_pylist()
            columns.append(_array([values[i] for i in rows], column.type))
    return pa.Table.from_arrays(columns, schema=table.schema)


def _take_numbers(column: pa.Array, index: np.ndarray) -> pa.Array:
    """The rows `index` of a float64 or int64 array (nulls kept), from its buffers."""
    validity, data = column.buffers()
    n, offset = len(column), column.offset
    dtype = np.float64 if column.type == pa.float64() else np.int64
    values = np.frombuffer(data, dtype=dtype, count=offset + n)[offset:][index]
    bitmap, nulls = None, 0
    if column.null_count:
        valid = np.unpackbits(np.frombuffer(validity, dtype=np.uint8), bitorder="little")[offset : offset + n][index]
        nulls = len(index) - int(np.count_nonzero(valid))
        bitmap = pa.py_buffer(np.packbits(valid, bitorder="little"))
    return pa.Array.from_buffers(column.type, len(index), [bitmap, pa.py_buffer(values)], nulls)


def read_table(path: Path, columns: list[str] | None = None) -> pa.Table:
    """A Parquet file whole: pq.read_table goes through pyarrow.dataset, which imports pandas (1-2 s)."""
    return pq.ParquetFile(path).read(columns=columns)


def _write_atomic(table: pa.Table, path: Path, compression: str = "zstd") -> None:
    """compression: "none" for the parts (temporary: merged, then removed; zstd costs them a third of
    their writing time), zstd for results.parquet."""
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp, compression=compression)
    os.replace(tmp, path)
