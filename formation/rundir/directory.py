"""The run directory: layout, Parquet tables written as they arrive, and atomic JSON.

Only this module owns the on-disk layout of a run (``docs/architecture.md``, "Run directory"); the
one-process harness (``formation/launch/inprocess.py``) and the distributed run (launcher, recorder)
both write through it, and every reader (``formation/analysis/metrics.py``,
``formation/analysis/plots.py``, the Python API ``formation/api.py``, sweeps, tests, benchmarks)
reads through it::

    <run>/scenario.toml              the scenario file as given
    <run>/scenario.resolved.json     every field resolved
    <run>/meta.json                  what every table holds (formation/rundir/meta.py)
    <run>/cars/<car_id>.parquet      telemetry, one row per control tick (TELEMETRY_SCHEMA,
                                     then the car's law's own columns)
    <run>/links/<src>__<dst>.parquet per-link sample log (LINK_SCHEMA)
    <run>/timing/<car_id>.parquet    loop timing, distributed runs only (TIMING_SCHEMA)
    <run>/body/<car_id>.parquet      a ROS 2 body's commands and odometry (BODY_SCHEMA)
    <run>/metrics.json               see formation/analysis/metrics_model.py
    <run>/recording.mcap             see formation/rundir/recording.py
    <run>/figures/                   see formation/analysis/plots.py
    <run>/log/                       launcher and per-car logs

Table format: plain Apache Parquet that every Parquet reader decodes (pandas, polars, DuckDB,
R's arrow): one column per signal under its own name, zstd level ``ZSTD_LEVEL``; each column has
the dtype its declaration gives it (``formation/rundir/tables.py``): float64 kept exact (a
leader tracks its reference to ~1e-13 m), stored BYTE_STREAM_SPLIT, and int64 (sequence numbers,
modes, flags) dictionary-encoded. Each Arrow field carries the declaration's ``unit`` and
``meaning`` as field metadata. :func:`read_table` gives every column as float64 numpy arrays, the
form the project computes with; :func:`read_arrow` gives the stored types. A table of a run
directory written before (the old compact codec) is decoded on reading
(``formation/rundir/legacy.py``).

Crash safety (choice: per-chunk part files merged at the end). A :class:`TableWriter` writes what
it has buffered (at most ``flush_every`` rows or ``flush_after_s`` seconds of arrivals) as a
complete Parquet file ``<table>.parts/<NNNNNN>.parquet`` (written to a ``.tmp`` name, then
renamed), and :meth:`TableWriter.close` merges the parts into ``<table>.parquet`` (atomically)
and removes them. A process killed at any moment therefore leaves only complete part files (it
loses what was not yet flushed); :func:`read_table` reads the merged file if it exists, else the
parts in order, so an interrupted or running recording is always readable, and
:meth:`RunDirectory.consolidate` merges leftover parts later. A single Parquet file per table
written with one row group per chunk would be unreadable after a SIGKILL (no footer). Files are
not fsync'ed (a killed process loses nothing the kernel has; a power cut may); JSON files are
(:func:`write_json`).

Bounded part files and memory. A long recording would leave one part file per flush (about one
a second per table). So every ``FAN_IN`` parts of one level are merged into one part of the next
level, ``<NNNNNN>-<MMMMMM>.parquet`` (the first and last flush it holds), written atomically
before its sources are removed; a reader skips the parts a merged one covers, so a crash in
between loses and doubles nothing. A table of n flushes so keeps at most
(FAN_IN - 1) ceil(log_FAN_IN n) part files (45 for a day of 1 s flushes), and every row is
rewritten about log_FAN_IN n times. Merging streams row groups (:func:`_merge_streaming`): its
memory is one row group plus the rows that arrived out of chunk order, whatever the length of
the recording. The merged table of more than ``IN_MEMORY_MAX_ROWS`` rows is written the same
way (row groups of ``ROW_GROUP_ROWS``); a smaller one is merged in memory, one row group.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute: sorting the merged parts)
import pyarrow.parquet as pq

from agents.car import TELEMETRY_COLUMNS, TELEMETRY_SCHEMA
from bus.closing import Closing
from formation.rundir import legacy
from formation.rundir.tables import (
    BODY_SCHEMA,
    ERROR_COLUMNS,
    ERROR_SCHEMA,
    TIMING_COLUMNS,
    TIMING_SCHEMA,
    telemetry_column,
)
from linklog import LINK_COLUMNS, LINK_SCHEMA
from linklog.column import Column

Table = dict[str, np.ndarray]
ColumnSpec = str | Column
"""A column given to a writer: its declaration, or a bare name (float64, no unit)."""

SCENARIO_FILE = "scenario.toml"
RESOLVED_FILE = "scenario.resolved.json"
METRICS_FILE = "metrics.json"
META_FILE = "meta.json"
RECORDING_FILE = "recording.mcap"
SUBDIRS: tuple[str, ...] = ("cars", "links", "timing", "figures", "log")
TABLE_SUFFIX = ".parquet"
PARTS_SUFFIX = ".parts"  # directory of the part files of a table still being recorded
ZSTD_LEVEL = 12  # measured: 0.1 s per 40 000 x 27 table, within 2 % of level 19's size
PART_ZSTD_LEVEL = 1  # part files: written while the run goes on, merged at the end
TABLE_FORMAT = ("Apache Parquet, zstd; float64 columns BYTE_STREAM_SPLIT, int64 columns "
                "dictionary-encoded; each column's unit and meaning also in its Arrow field "
                "metadata")
"""How :func:`write_table` stores a table (``meta.json`` quotes it)."""

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_PART_RE = re.compile(r"(\d+)(?:-(\d+))?\.parquet")
FAN_IN = 16  # parts of one level merged into one of the next level (module docstring)
ROW_GROUP_ROWS = 16_384  # rows per row group of a merged part or a streamed table
IN_MEMORY_MAX_ROWS = 262_144  # a merged table up to this many rows is merged in memory
_ARROW_TYPES = {"float64": pa.float64(), "int64": pa.int64()}


def validate_id(car_id: str) -> str:
    """Return ``car_id`` if it is a safe file-name component, else raise ValueError.

    Allowed: letters, digits, ``_ . -``, not starting with a punctuation mark, and no ``__``
    (the separator of link file names ``<src>__<dst>.parquet``).
    """
    if not isinstance(car_id, str) or not _NAME_RE.match(car_id) or "__" in car_id:
        raise ValueError(
            f"invalid car id {car_id!r}: use letters, digits, '_', '.', '-' (no '__', no '/')"
        )
    return car_id


# ------------------------------------------------------------------------------ Parquet I/O
def _columns(columns: Sequence[ColumnSpec]) -> tuple[Column | str, ...]:
    cols = tuple(columns)
    if not cols:
        raise ValueError("a table needs at least one column")
    names = [_name(c) for c in cols]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate column names in {names}")
    for n in names:
        if not isinstance(n, str) or not n or any(ch in n for ch in ",\n\r\""):
            raise ValueError(f"invalid column name {n!r}")
    return cols


def _name(column: ColumnSpec) -> str:
    return column.name if isinstance(column, Column) else column


def _dtype(column: ColumnSpec) -> str:
    return column.dtype if isinstance(column, Column) else "float64"


def _field(column: ColumnSpec) -> pa.Field:
    """The Arrow field of a column: its dtype, and its unit and meaning when declared."""
    if isinstance(column, Column):
        return pa.field(column.name, _ARROW_TYPES[column.dtype], metadata={
            "unit": column.unit, "meaning": column.meaning})
    return pa.field(column, pa.float64())


def check_integral(name: str, values: np.ndarray) -> None:
    """ValueError naming column `name` and the first row whose value is not an integer (NaN and
    infinities included): what an ``int64`` column refuses."""
    a = np.asarray(values, dtype=np.float64)
    bad = ~np.isfinite(a) | (a != np.round(a)) | (np.abs(a) >= 2.0**63)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"column {name!r} is declared int64 but row {i} holds {float(a[i])!r}")


def _array(column: ColumnSpec, values: np.ndarray) -> pa.Array:
    a = np.asarray(values)
    if _dtype(column) == "int64":
        if a.dtype.kind not in "iub":
            check_integral(_name(column), a)
        return pa.array(a.astype(np.int64, copy=False), type=pa.int64())
    return pa.array(a.astype(np.float64, copy=False), type=pa.float64())


def to_arrow(table: Mapping[str, np.ndarray],
             columns: Sequence[ColumnSpec] | None = None) -> pa.Table:
    """An Arrow table of `table`'s columns in ``columns`` order (default: the mapping's order,
    every column float64), each with its declared dtype, unit and meaning.

    ValueError for a missing column, columns of unequal lengths, or a value an ``int64``
    column cannot hold (naming the column and the row).
    """
    cols = _columns(tuple(table.keys()) if columns is None else columns)
    missing = [_name(c) for c in cols if _name(c) not in table]
    if missing:
        raise ValueError(f"table lacks columns {missing}")
    values = [np.asarray(table[_name(c)]).reshape(-1) for c in cols]
    if len({a.size for a in values}) > 1:
        raise ValueError(f"columns of unequal lengths {sorted({a.size for a in values})}")
    arrays = [_array(c, v) for c, v in zip(cols, values, strict=True)]
    return pa.Table.from_arrays(arrays, schema=pa.schema([_field(c) for c in cols]))


def _encodings(schema: pa.Schema) -> tuple[list[str] | bool, list[str] | bool]:
    """``(use_dictionary, use_byte_stream_split)`` of a run table: float64 columns
    BYTE_STREAM_SPLIT, the others (int64) dictionary-encoded."""
    floats = [f.name for f in schema if pa.types.is_floating(f.type)]
    others = [f.name for f in schema if not pa.types.is_floating(f.type)]
    return others or False, floats or False


def _write_parquet(path: Path, table: pa.Table, level: int = ZSTD_LEVEL,
                   encodings: bool = True) -> None:
    """Write ``table`` to ``path`` atomically (a ``.tmp`` file in the same directory, renamed):
    zstd, float64 columns BYTE_STREAM_SPLIT and the others dictionary-encoded (``encodings``;
    False: Parquet's plain encoding, for the part files written while a run goes on)."""
    dictionary, split = _encodings(table.schema) if encodings else (False, False)
    tmp = path.with_name(path.name + ".tmp")
    try:
        pq.write_table(
            table, tmp, compression="zstd", compression_level=level,
            use_dictionary=dictionary, use_byte_stream_split=split,
        )
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def parts_dir(path: str | Path) -> Path:
    """The directory of the part files of the table ``path`` (``x.parquet`` -> ``x.parts``)."""
    p = Path(path)
    return p.with_name(p.name.removesuffix(TABLE_SUFFIX) + PARTS_SUFFIX)


ORDER_COLUMN = "_chunk"
"""Part files of a recorded table only: the sequence number of the telemetry chunk each row came
in. Chunks can arrive out of order (a lost chunk is put again later, formation.process.delivery);
merging sorts the rows by it (stable: a chunk's rows keep their order) and drops it."""
_ORDER = Column(ORDER_COLUMN, "", "sequence number of the telemetry chunk of the row", "int64")


def _merge_parts(parts: list[Path]) -> pa.Table:
    """The rows of a table's part files, in chunk order where they carry ORDER_COLUMN."""
    t = pa.concat_tables([pq.read_table(f) for f in parts])
    if ORDER_COLUMN in t.column_names:
        order = pa.compute.sort_indices(t, sort_keys=[(ORDER_COLUMN, "ascending")])
        t = t.take(order).drop_columns([ORDER_COLUMN])
    return t


def part_files(path: Path) -> list[Path]:
    """The part files of the table ``path`` that hold its rows, in flush order: a merged part
    ``<a>-<b>.parquet`` stands for the parts a..b it was made of (any left over after a crash
    are skipped)."""
    d = parts_dir(path)
    if not d.is_dir():
        return []
    spans = []
    for f in d.glob(f"*{TABLE_SUFFIX}"):
        m = _PART_RE.fullmatch(f.name)
        if m is not None:
            first = int(m[1])
            spans.append((first, -int(m[2] or first), f.name, f))
    spans.sort()
    out, covered = [], -1
    for first, minus_last, _, f in spans:
        if first > covered:
            out.append(f)
            covered = -minus_last
    return out


def _units(parts: Sequence[Path]) -> list[tuple[pq.ParquetFile, int, float]]:
    """(file, row group, smallest ORDER_COLUMN value in it or -inf) of every row group of
    ``parts``, in order (the minimum from the Parquet statistics when present)."""
    out = []
    for f in parts:
        pf = pq.ParquetFile(f)
        names = pf.schema_arrow.names
        j = names.index(ORDER_COLUMN) if ORDER_COLUMN in names else None
        for g in range(pf.metadata.num_row_groups):
            lo = -math.inf
            if j is not None:
                stats = pf.metadata.row_group(g).column(j).statistics
                if stats is not None and stats.has_min_max:
                    lo = float(stats.min)
                else:
                    lo = float(pa.compute.min(pf.read_row_group(g, columns=[ORDER_COLUMN])
                                              [ORDER_COLUMN]).as_py())
            out.append((pf, g, lo))
    return out


def _merge_streaming(parts: Sequence[Path], dest: Path, keep_order: bool = False,
                     level: int = 1) -> int:
    """Write the rows of ``parts`` to ``dest`` (atomically, plain Parquet, zstd ``level``,
    row groups of ROW_GROUP_ROWS), in chunk order where they carry ORDER_COLUMN: a row is
    written once no row group still to come can hold a smaller chunk number, so memory holds
    one row group plus the rows that came out of order. ``keep_order``: keep ORDER_COLUMN (a
    merged part); else it is dropped (the merged table). Returns the number of rows."""
    units = _units(parts)
    later = [math.inf] * (len(units) + 1)  # smallest chunk of the row groups after each one
    for i in range(len(units) - 1, -1, -1):
        later[i] = min(units[i][2], later[i + 1])
    tmp = dest.with_name(dest.name + ".tmp")
    writer: pq.ParquetWriter | None = None
    held: list[pa.Table] = []  # rows waiting for smaller chunk numbers
    ready: list[pa.Table] = []  # rows in order, not yet written
    n_ready = n_rows = 0

    def write(tables: list[pa.Table]) -> None:
        nonlocal writer
        t = pa.concat_tables(tables).combine_chunks()
        if ORDER_COLUMN in t.column_names and not keep_order:
            t = t.drop_columns([ORDER_COLUMN])
        if writer is None:  # the encodings of write_table's (_encodings)
            dictionary, split = _encodings(t.schema)
            writer = pq.ParquetWriter(tmp, t.schema, compression="zstd", compression_level=level,
                                      use_dictionary=dictionary, use_byte_stream_split=split)
        writer.write_table(t, row_group_size=ROW_GROUP_ROWS)

    try:
        for i, (pf, g, _) in enumerate(units):
            t = pf.read_row_group(g, use_threads=False)
            n_rows += t.num_rows
            if ORDER_COLUMN in t.column_names:
                held.append(t)
                pool = pa.concat_tables(held)
                pool = pool.take(pa.compute.sort_indices(pool, [(ORDER_COLUMN, "ascending")]))
                now = pa.compute.less(pool[ORDER_COLUMN], later[i + 1])
                n_now = int(pa.compute.sum(now).as_py() or 0)
                held = [pool.slice(n_now)] if n_now < pool.num_rows else []
                t = pool.slice(0, n_now)
            ready.append(t)
            n_ready += t.num_rows
            if n_ready >= ROW_GROUP_ROWS:
                write(ready)
                ready, n_ready = [], 0
        ready += held  # empty: the last row group releases every held row (later = inf)
        if not ready and writer is None:  # no rows at all: an empty table of the parts' columns
            ready = [pq.ParquetFile(parts[0]).schema_arrow.empty_table()]
        if ready:
            write(ready)
        assert writer is not None  # write() made it
        writer.close()
        os.replace(tmp, dest)
    except BaseException:
        if writer is not None:
            writer.close()
        tmp.unlink(missing_ok=True)
        raise
    return n_rows


def table_exists(path: str | Path) -> bool:
    """True if the table ``path`` has rows on disk: the merged file, or at least one part."""
    return Path(path).is_file() or bool(part_files(Path(path)))


def write_table(
    path: str | Path, table: Mapping[str, np.ndarray],
    columns: Sequence[ColumnSpec] | None = None,
) -> None:
    """Write a whole table (``columns`` order and declarations, default: the table's own order,
    float64), atomically.

    A whole table supersedes any part files of the same table (they are removed).
    """
    p = Path(path)
    _write_parquet(p, to_arrow(table, columns))
    shutil.rmtree(parts_dir(p), ignore_errors=True)


def write_arrow(path: str | Path, table: pa.Table) -> None:
    """Write an Arrow table as a run table (the encodings of :func:`write_table`), atomically."""
    _write_parquet(Path(path), table)


def read_arrow(path: str | Path) -> pa.Table:
    """A table as Arrow, with its stored types: the merged file if it exists, else its part
    files in order. A table of the old compact form comes back as plain float64.

    Raises FileNotFoundError if neither exists, ValueError if a file is not a readable table.
    """
    p = Path(path)
    try:
        if p.is_file():
            return legacy.decode(pq.read_table(p))
        parts = part_files(p)
        if not parts:
            if parts_dir(p).is_dir():
                raise ValueError(f"{p}: recording started, no rows written yet")
            raise FileNotFoundError(f"{p}: no such table")
        return _merge_parts(parts)
    except (pa.ArrowInvalid, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(f"{p}: not a readable Parquet table: {exc}") from exc


def read_table(path: str | Path) -> Table:
    """A table as float64 numpy columns (file order); see :func:`read_arrow`.

    Integer columns (``seq``, ``mode``, flags) come back as float64 with integral values.
    """
    t = read_arrow(path)
    return {
        n: np.ascontiguousarray(t[n].to_numpy(), dtype=np.float64) for n in t.column_names
    }


def consolidate(path: str | Path, columns: Sequence[ColumnSpec] | None = None) -> bool:
    """Merge the part files of ``path`` into it and remove them; True if anything was merged.

    A merged file that already exists wins (the parts are leftovers of an interrupted merge);
    with no parts and no file, an empty table of ``columns`` is written if they are given. If
    the merge fails, the parts stay.
    """
    p = Path(path)
    parts = part_files(p)
    if not p.is_file():
        rows = sum(pq.ParquetFile(f).metadata.num_rows for f in parts)
        if parts and rows > IN_MEMORY_MAX_ROWS:
            _merge_streaming(parts, p, level=ZSTD_LEVEL)  # bounded memory
        elif parts:
            _write_parquet(p, _merge_parts(parts))
        elif columns is not None:
            _write_parquet(p, to_arrow({_name(c): np.empty(0) for c in columns}, columns))
    existed = parts_dir(p).is_dir()
    shutil.rmtree(parts_dir(p), ignore_errors=True)
    return existed


class TableWriter(Closing):
    """Incremental, crash-safe writer of one table (see the module docstring).

    Parameters
    ----------
    path : str or Path
        The table (``<name>.parquet``); its parent directory must exist. An existing table and
        its parts are replaced.
    columns : sequence of Column or str
        The columns, in file order: declarations (their dtype, unit and meaning are stored) or
        bare names (float64).
    flush_every : int
        Rows buffered in memory before a part file is written (>= 1).
    flush_after_s : float or None
        Also write a part when rows have been buffered this long (s, by ``time.monotonic``,
        checked on every append and by :meth:`flush_if_due`). A crash loses at most the rows
        buffered.
    chunk_ordered : bool
        Rows come in numbered chunks that may arrive out of order (``append_rows(rows, chunk)``);
        the merged table has them in chunk order (``ORDER_COLUMN``).

    Rows are refused (ValueError, nothing appended) when an ``int64`` column would get a value
    that is not an integer. Use as a context manager, or call :meth:`close` (which merges the
    parts).
    """

    def __init__(
        self,
        path: str | Path,
        columns: Sequence[ColumnSpec],
        flush_every: int = 1000,
        flush_after_s: float | None = None,
        chunk_ordered: bool = False,
    ) -> None:
        self._specs = _columns(columns)
        self.columns: tuple[str, ...] = tuple(_name(c) for c in self._specs)
        self._ints = [i for i, c in enumerate(self._specs) if _dtype(c) == "int64"]
        self.chunk_ordered = bool(chunk_ordered)
        if int(flush_every) < 1:
            raise ValueError(f"flush_every must be >= 1, got {flush_every}")
        self.path = Path(path)
        self.flush_every = int(flush_every)
        self.flush_after_s = flush_after_s
        self._pending: list[np.ndarray] = []  # each (rows, ncols)
        self._n_pending = 0
        self._t_first_pending = 0.0
        self._parts = 0
        self._levels: list[list[tuple[int, int]]] = [[]]  # (first, last flush) per level
        self._closed = False
        self.rows_written = 0
        self.path.unlink(missing_ok=True)
        shutil.rmtree(parts_dir(self.path), ignore_errors=True)
        parts_dir(self.path).mkdir()

    # -- writing -------------------------------------------------------------------------
    def append_row(self, row: Sequence[float] | Mapping[str, float]) -> None:
        """Append one row: a sequence in column order, or a mapping with every column."""
        if isinstance(row, Mapping):
            missing = [c for c in self.columns if c not in row]
            if missing:
                raise ValueError(f"row lacks columns {missing}")
            values = [row[c] for c in self.columns]
        else:
            values = list(row)
            if len(values) != len(self.columns):
                raise ValueError(f"row has {len(values)} values, table has {len(self.columns)}")
        self._add(np.asarray(values, dtype=np.float64).reshape(1, -1))

    def append_rows(self, rows: np.ndarray, chunk: int | None = None) -> None:
        """Append a (rows, columns) array in column order; ``chunk``: its chunk's sequence
        number, required by a ``chunk_ordered`` writer (and refused by another)."""
        arr = np.asarray(rows, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != len(self.columns):
            raise ValueError(f"expected shape (n, {len(self.columns)}), got {arr.shape}")
        if (chunk is None) == self.chunk_ordered:
            raise ValueError(f"{self.path}: a chunk number is required exactly when the writer "
                             f"is chunk_ordered (it is {self.chunk_ordered})")
        if chunk is not None:
            arr = np.column_stack((arr, np.full(arr.shape[0], float(chunk))))
        self._add(arr)

    def append_columns(self, chunk: Mapping[str, np.ndarray]) -> None:
        """Append a chunk given as equal-length columns (every column of the table)."""
        missing = [c for c in self.columns if c not in chunk]
        if missing:
            raise ValueError(f"chunk lacks columns {missing}")
        cols = [np.asarray(chunk[c], dtype=np.float64).reshape(-1) for c in self.columns]
        n = {len(c) for c in cols}
        if len(n) != 1:
            raise ValueError(f"columns of unequal lengths {sorted(n)}")
        self._add(np.column_stack(cols) if cols[0].size else np.empty((0, len(cols))))

    def flush(self) -> None:
        """Write every buffered row as one complete part file."""
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        if not self._pending:
            return
        data = self._pending[0] if len(self._pending) == 1 else np.vstack(self._pending)
        specs = (*self._specs, _ORDER) if self.chunk_ordered else self._specs
        table = to_arrow({_name(c): data[:, i] for i, c in enumerate(specs)}, specs)
        self._pending.clear()
        self._n_pending = 0
        _write_parquet(parts_dir(self.path) / f"{self._parts:06d}{TABLE_SUFFIX}", table,
                       PART_ZSTD_LEVEL, encodings=False)
        self._levels[0].append((self._parts, self._parts))
        self._parts += 1
        self.rows_written += data.shape[0]
        self._compact()
        # Arrow's allocator keeps the pages a part or a merge freed; handing them back is what
        # keeps a long recording's memory flat (a no-op costs well under a microsecond)
        pa.default_memory_pool().release_unused()

    @property
    def part_files(self) -> int:
        """The part files the table has on disk now (bounded: the module docstring)."""
        return sum(len(level) for level in self._levels)

    def _compact(self) -> None:
        """Merge every FAN_IN parts of one level into one of the next (module docstring)."""
        d = parts_dir(self.path)
        level = 0
        while len(self._levels[level]) >= FAN_IN:
            spans = self._levels[level]
            first, last = spans[0][0], spans[-1][1]
            names = [_part_name(a, b) for a, b in spans]
            _merge_streaming([d / n for n in names], d / _part_name(first, last),
                             keep_order=True)
            for n in names:
                (d / n).unlink(missing_ok=True)
            self._levels[level] = []
            if level + 1 == len(self._levels):
                self._levels.append([])
            self._levels[level + 1].append((first, last))
            level += 1

    def flush_if_due(self) -> None:
        """Flush if rows have waited ``flush_after_s`` (call it when nothing is appended)."""
        if (self._pending and self.flush_after_s is not None
                and time.monotonic() - self._t_first_pending >= self.flush_after_s):
            self.flush()

    def close(self) -> None:
        """Flush, merge the parts into the table and remove them (idempotent)."""
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._closed = True
            consolidate(self.path, self._specs)

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    # -- internals -----------------------------------------------------------------------
    def _add(self, arr: np.ndarray) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        if arr.shape[0] == 0:
            return
        for i in self._ints:
            check_integral(self.columns[i], arr[:, i])
        if not self._pending:
            self._t_first_pending = time.monotonic()
        self._pending.append(arr)
        self._n_pending += arr.shape[0]
        if self._n_pending >= self.flush_every:
            self.flush()
        else:
            self.flush_if_due()


def _part_name(first: int, last: int) -> str:
    """File name of a part holding the flushes first..last."""
    return (f"{first:06d}" if first == last else f"{first:06d}-{last:06d}") + TABLE_SUFFIX


# ------------------------------------------------------------------------------ JSON
def _jsonable(obj: Any) -> Any:
    """Plain JSON types; numpy scalars and arrays converted; NaN and inf become null."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (str, bool)) or obj is None:
        return obj
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    raise ValueError(f"cannot write {type(obj).__name__} to JSON: {obj!r}")


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as JSON atomically: a temporary file in the same directory, fsync, rename.

    Readers see either the previous file or the complete new one, never a partial one. numpy
    scalars and arrays are converted; non-finite floats (NaN, inf) are written as ``null``.
    """
    p = Path(path)
    text = json.dumps(_jsonable(obj), indent=2, sort_keys=False, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def read_json(path: str | Path) -> Any:
    """Read a JSON file."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


def default_run_path(
    scenario_name: str, root: str | Path = "runs", now: datetime | None = None
) -> Path:
    """``<root>/<scenario_name>-<YYYYmmdd-HHMMSS>``, with ``-2``, ``-3``, ... if it exists.

    The name is reduced to safe file-name characters. The path is not created.
    """
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(scenario_name)).strip("._") or "run"
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{name}-{stamp}"
    candidate, k = base, 2
    while candidate.exists():
        candidate = base.with_name(f"{base.name}-{k}")
        k += 1
    return candidate


def _entry(name: str) -> property:
    """A read-only attribute: the path of the run directory's entry ``name``."""

    def path(self: RunDirectory) -> Path:
        return self.path / name

    return property(path, doc=f"<run directory>/{name}")


class RunDirectory:
    """A run directory: creates the layout and names every file in it.

    Parameters
    ----------
    path : str or Path
        The run directory.
    create : bool
        True (default): create it and its subdirectories (``cars``, ``links``, ``timing``,
        ``figures``, ``log``) if missing. False: open an existing run directory; raise
        ValueError (with what is missing) if ``path`` is not one.
    """

    def __init__(self, path: str | Path, create: bool = True) -> None:
        self.path = Path(path)
        if create:
            self.path.mkdir(parents=True, exist_ok=True)
            for sub in SUBDIRS:
                (self.path / sub).mkdir(exist_ok=True)
        else:
            problem = self.problem(self.path)
            if problem is not None:
                raise ValueError(f"{self.path} is not a run directory: {problem}")

    @staticmethod
    def problem(path: str | Path) -> str | None:
        """Why ``path`` is not a readable run directory, or None if it is one."""
        p = Path(path)
        if not p.is_dir():
            return "no such directory"
        if not (p / "cars").is_dir():
            return "it has no cars/ subdirectory"
        if not _table_names(p / "cars"):
            if any((p / "cars").glob("*.csv")):
                return ("cars/ holds CSV tables of an older version; this one reads Parquet "
                        "(*.parquet)")
            return f"cars/ holds no telemetry (*{TABLE_SUFFIX})"
        return None

    @classmethod
    def open(cls, path: str | Path) -> RunDirectory:
        """Open an existing run directory (ValueError if it is not one)."""
        return cls(path, create=False)

    # -- paths ---------------------------------------------------------------------------
    scenario_path = _entry(SCENARIO_FILE)
    resolved_path = _entry(RESOLVED_FILE)
    metrics_path = _entry(METRICS_FILE)
    meta_path = _entry(META_FILE)
    recording_path = _entry(RECORDING_FILE)
    figures_dir = _entry("figures")
    log_dir = _entry("log")

    def car_path(self, car_id: str) -> Path:
        return self.path / "cars" / f"{validate_id(car_id)}{TABLE_SUFFIX}"

    def link_path(self, src: str, dst: str) -> Path:
        return self.path / "links" / f"{validate_id(src)}__{validate_id(dst)}{TABLE_SUFFIX}"

    def timing_path(self, car_id: str) -> Path:
        return self.path / "timing" / f"{validate_id(car_id)}{TABLE_SUFFIX}"

    def body_path(self, car_id: str) -> Path:
        return self.path / "body" / f"{validate_id(car_id)}{TABLE_SUFFIX}"

    def table_paths(self) -> list[Path]:
        """Every table of the run (merged or still in parts), as ``<name>.parquet`` paths."""
        return [self.path / sub / f"{name}{TABLE_SUFFIX}"
                for sub in ("cars", "links", "timing", "body")
                for name in _table_names(self.path / sub)]

    # -- writing -------------------------------------------------------------------------
    def write_scenario(self, source: str | Path | None = None, text: str | None = None) -> None:
        """Copy the scenario file as given (``source``), or write its ``text``."""
        if (source is None) == (text is None):
            raise ValueError("give exactly one of source (a file) or text")
        if source is not None:
            shutil.copyfile(source, self.scenario_path)
        else:
            tmp = self.scenario_path.with_suffix(".toml.tmp")
            tmp.write_text(str(text), encoding="utf-8")
            os.replace(tmp, self.scenario_path)

    def write_resolved(self, resolved: Mapping[str, Any]) -> None:
        """Write ``scenario.resolved.json`` (atomically)."""
        write_json(self.resolved_path, resolved)

    def write_metrics(self, metrics: Mapping[str, Any]) -> None:
        """Write ``metrics.json`` (atomically) from its JSON form; the model and the reader are
        ``formation.analysis.metrics_model`` and ``formation.analysis.metrics_file``."""
        write_json(self.metrics_path, metrics)

    def car_writer(self, car_id: str, flush_every: int = 1000,
                   flush_after_s: float | None = None, chunk_ordered: bool = False,
                   columns: Sequence[ColumnSpec] = TELEMETRY_SCHEMA) -> TableWriter:
        """Incremental writer of ``cars/<car_id>.parquet``: ``columns``, the car's telemetry
        columns (``agents.car.telemetry_schema``: TELEMETRY_SCHEMA, then its law's)."""
        return TableWriter(self.car_path(car_id), columns, flush_every, flush_after_s,
                           chunk_ordered=chunk_ordered)

    def link_writer(self, src: str, dst: str, flush_every: int = 1000,
                    flush_after_s: float | None = None, chunk_ordered: bool = False
                    ) -> TableWriter:
        """Incremental writer of ``links/<src>__<dst>.parquet`` (LINK_SCHEMA)."""
        return TableWriter(self.link_path(src, dst), LINK_SCHEMA, flush_every, flush_after_s,
                           chunk_ordered=chunk_ordered)

    def timing_writer(self, car_id: str, flush_every: int = 1000,
                      flush_after_s: float | None = None, chunk_ordered: bool = False
                      ) -> TableWriter:
        """Incremental writer of ``timing/<car_id>.parquet`` (TIMING_SCHEMA)."""
        return TableWriter(self.timing_path(car_id), TIMING_SCHEMA, flush_every, flush_after_s,
                           chunk_ordered=chunk_ordered)

    def body_writer(self, car_id: str, flush_every: int = 1000,
                    flush_after_s: float | None = None, chunk_ordered: bool = False
                    ) -> TableWriter:
        """Incremental writer of ``body/<car_id>.parquet`` (BODY_SCHEMA); creates ``body/``."""
        self.body_path(car_id).parent.mkdir(exist_ok=True)
        return TableWriter(self.body_path(car_id), BODY_SCHEMA, flush_every, flush_after_s,
                           chunk_ordered=chunk_ordered)

    def write_telemetry(self, car_id: str, table: Mapping[str, np.ndarray]) -> None:
        """Write a whole telemetry table: TELEMETRY_SCHEMA first, then every other column in
        the table's order (the law's own, then those a finalised run adds: ERROR_SCHEMA),
        each as declared (``formation/rundir/tables.py``: `telemetry_column`), an undeclared
        one as float64. Atomic: a reader sees the old table or the new one."""
        cols = TELEMETRY_SCHEMA + tuple(telemetry_column(c) for c in table
                                        if c not in TELEMETRY_COLUMNS)
        write_table(self.car_path(car_id), table, cols)

    def write_link(self, src: str, dst: str, table: Mapping[str, np.ndarray]) -> None:
        """Write a whole per-link sample log (LINK_SCHEMA)."""
        write_table(self.link_path(src, dst), table, LINK_SCHEMA)

    def consolidate(self) -> int:
        """Merge the part files left by an interrupted recording; the number of tables merged."""
        return sum(consolidate(p) for p in self.table_paths())

    # -- reading -------------------------------------------------------------------------
    def car_ids(self) -> list[str]:
        """Car ids with a telemetry table, sorted."""
        return _table_names(self.path / "cars")

    def read_telemetry(self) -> dict[str, Table]:
        """Every ``cars/<id>.parquet``, keyed by car id."""
        return {cid: read_table(self.car_path(cid)) for cid in self.car_ids()}

    def read_links(self) -> dict[tuple[str, str], Table]:
        """Every ``links/<src>__<dst>.parquet``, keyed by (src, dst)."""
        out: dict[tuple[str, str], Table] = {}
        for name in _table_names(self.path / "links"):
            src, sep, dst = name.partition("__")
            if sep and src and dst:
                out[(src, dst)] = read_table(self.link_path(src, dst))
        return out

    def read_timing(self) -> dict[str, Table]:
        """Every ``timing/<id>.parquet``, keyed by car id (empty for a one-process run)."""
        return {c: read_table(self.timing_path(c)) for c in _table_names(self.path / "timing")}

    def read_body(self) -> dict[str, Table]:
        """Every ``body/<id>.parquet`` (cars with a ROS 2 body), keyed by car id."""
        return {c: read_table(self.body_path(c)) for c in _table_names(self.path / "body")}

    def read_resolved(self) -> dict[str, Any] | None:
        """``scenario.resolved.json``, or None if absent."""
        return read_json(self.resolved_path) if self.resolved_path.exists() else None



def _table_names(directory: Path) -> list[str]:
    """Names of the tables in ``directory``: merged files and tables with parts, sorted."""
    if not directory.is_dir():
        return []
    names = {p.name.removesuffix(TABLE_SUFFIX) for p in directory.glob(f"*{TABLE_SUFFIX}")}
    names |= {p.name.removesuffix(PARTS_SUFFIX) for p in directory.glob(f"*{PARTS_SUFFIX}")
              if p.is_dir() and any(p.glob(f"*{TABLE_SUFFIX}"))}
    return sorted(names)


__all__ = [
    "ERROR_COLUMNS", "ERROR_SCHEMA", "LINK_COLUMNS", "LINK_SCHEMA", "META_FILE", "METRICS_FILE",
    "ORDER_COLUMN", "RECORDING_FILE", "RESOLVED_FILE", "SCENARIO_FILE", "TABLE_FORMAT",
    "TELEMETRY_COLUMNS", "TELEMETRY_SCHEMA", "TIMING_COLUMNS", "TIMING_SCHEMA", "ColumnSpec",
    "RunDirectory", "Table", "TableWriter", "check_integral", "consolidate", "default_run_path",
    "parts_dir", "read_arrow", "read_json", "read_table", "table_exists", "to_arrow",
    "validate_id", "write_arrow", "write_json", "write_table",
]
