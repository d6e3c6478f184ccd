"""The run directory: layout, incremental CSV tables and atomic JSON.

Only this module owns the on-disk layout of a run (``docs/architecture.md``, "Run directory"); the
one-process harness (``formation/inprocess.py``) and the distributed run (launcher, recorder) both
write through it, and ``formation/metrics.py`` and ``formation/plots.py`` read through it::

    <run>/scenario.toml            the scenario file as given
    <run>/scenario.resolved.json   every field resolved
    <run>/cars/<car_id>.csv        telemetry, one row per control tick (TELEMETRY_COLUMNS)
    <run>/links/<src>__<dst>.csv   per-link sample log (LINK_COLUMNS)
    <run>/timing/<car_id>.csv      loop timing, distributed runs only (TIMING_COLUMNS)
    <run>/metrics.json             see formation/metrics.py
    <run>/figures/                 see formation/plots.py
    <run>/log/                     launcher and per-car logs

CSV format: one header line of column names, then one line per row, comma separated, numbers as
``%.15g`` (``%.17g`` for time stamps, whose names start with ``t_``, so run-clock stamps far from
the epoch keep sub-microsecond resolution), ``nan`` for a missing value, ``\\n`` line ends.

Crash safety: a :class:`TableWriter` writes only whole lines, in one ``write`` call per chunk on
an unbuffered file, so a process killed at any moment leaves a file whose complete lines are all
valid rows; it loses at most the rows not yet flushed (``flush_every`` rows). :func:`read_table`
ignores a truncated last line (one without its ``\\n``), so a file written by a killed process
(or one still being written) is always readable. Files are not fsync'ed (a killed process loses
nothing the kernel has; a power cut may); JSON files are (:func:`write_json`).
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from agents.car import TELEMETRY_COLUMNS
from linklog import LINK_COLUMNS

Table = dict[str, np.ndarray]

# The tables' columns are owned by their writers: the car (agents/car.py) and the harness's and
# the bus's link logs (agents/harness.py, bus/subscription.py: equal, checked by a test).
ERROR_COLUMNS: tuple[str, ...] = ("err_local_m", "err_global_m")
"""Appended to ``cars/<id>.csv`` when a run is finalised (errors need every car's true path):
leader: |p_L - p*| and NaN; follower: local |p_k(t) - p_{k-1}(t - T)| and global
|p_k(t) - p_L(t - D_k)| (``formation/metrics.py``), m."""
TIMING_COLUMNS: tuple[str, ...] = (
    "tick", "t_s", "lateness_s", "compute_s", "sample_to_actuation_s", "missed",
)  # fmt: skip

SCENARIO_FILE = "scenario.toml"
RESOLVED_FILE = "scenario.resolved.json"
METRICS_FILE = "metrics.json"
SUBDIRS: tuple[str, ...] = ("cars", "links", "timing", "figures", "log")

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_DEFAULT_FMT = "%.15g"
_TIME_FMT = "%.17g"


def column_format(name: str) -> str:
    """printf format of a column: ``%.17g`` for time stamps (``t_*``), ``%.15g`` otherwise.

    15 significant digits keep round-off-level errors readable (a leader 4 m from the origin
    tracks its reference to ~1e-13 m: ``%.9g`` would round that to 1e-8 m).
    """
    return _TIME_FMT if name.startswith("t_") else _DEFAULT_FMT


def validate_id(car_id: str) -> str:
    """Return ``car_id`` if it is a safe file-name component, else raise ValueError.

    Allowed: letters, digits, ``_ . -``, not starting with a punctuation mark, and no ``__``
    (the separator of link file names ``<src>__<dst>.csv``).
    """
    if not isinstance(car_id, str) or not _NAME_RE.match(car_id) or "__" in car_id:
        raise ValueError(
            f"invalid car id {car_id!r}: use letters, digits, '_', '.', '-' (no '__', no '/')"
        )
    return car_id


def format_rows(data: np.ndarray, fmts: Sequence[str]) -> str:
    """Format a 2-D array (rows, columns) as CSV lines, each ending in ``\\n``."""
    if data.ndim != 2 or data.shape[1] != len(fmts):
        raise ValueError(f"expected a (rows, {len(fmts)}) array, got shape {data.shape}")
    if data.shape[0] == 0:
        return ""
    line = ",".join(fmts) + "\n"
    # One C-level printf per row over Python floats: as fast as np.savetxt, without its checks.
    return "".join([line % row for row in map(tuple, data.tolist())])


class TableWriter:
    """Incremental CSV writer of one table: header once, then rows or column chunks.

    Parameters
    ----------
    path : str or Path
        File to create (truncated if it exists). Its parent directory must exist.
    columns : sequence of str
        Column names, in file order.
    flush_every : int
        Rows buffered in memory before they are written (>= 1). A crash loses at most this many
        rows; every line on disk is always complete.

    Notes
    -----
    Each flush formats the buffered rows in one pass (printf-style, as ``np.savetxt``) and writes
    them with a single ``write`` call on an unbuffered file: the operating system never sees half a
    line from this writer. Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self, path: str | Path, columns: Sequence[str], flush_every: int = 1000
    ) -> None:
        cols = tuple(columns)
        if not cols:
            raise ValueError("a table needs at least one column")
        if len(set(cols)) != len(cols):
            raise ValueError(f"duplicate column names in {cols}")
        for c in cols:
            if not c or any(ch in c for ch in ",\n\r\""):
                raise ValueError(f"invalid column name {c!r}")
        if int(flush_every) < 1:
            raise ValueError(f"flush_every must be >= 1, got {flush_every}")
        self.path = Path(path)
        self.columns = cols
        self.flush_every = int(flush_every)
        self._fmts = [column_format(c) for c in cols]
        self._pending: list[np.ndarray] = []  # each (rows, ncols)
        self._n_pending = 0
        self.rows_written = 0
        self._fh = open(self.path, "wb", buffering=0)  # noqa: SIM115 (closed in close())
        self._write((",".join(cols) + "\n").encode("ascii"))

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

    def append_rows(self, rows: np.ndarray) -> None:
        """Append a (rows, columns) array in column order."""
        arr = np.asarray(rows, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != len(self.columns):
            raise ValueError(f"expected shape (n, {len(self.columns)}), got {arr.shape}")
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
        """Write every buffered row (whole lines, one write call)."""
        if self._fh is None:
            raise ValueError(f"{self.path}: writer is closed")
        if not self._pending:
            return
        data = self._pending[0] if len(self._pending) == 1 else np.vstack(self._pending)
        self._pending.clear()
        self._n_pending = 0
        self._write(format_rows(data, self._fmts).encode("ascii"))
        self.rows_written += data.shape[0]

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if self._fh is None:
            return
        try:
            self.flush()
        finally:
            self._fh.close()
            self._fh = None

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._fh is None

    def __enter__(self) -> TableWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------
    def _add(self, arr: np.ndarray) -> None:
        if self._fh is None:
            raise ValueError(f"{self.path}: writer is closed")
        if arr.shape[0] == 0:
            return
        self._pending.append(arr)
        self._n_pending += arr.shape[0]
        if self._n_pending >= self.flush_every:
            self.flush()

    def _write(self, data: bytes) -> None:
        if self._fh is None:
            raise ValueError(f"{self.path}: writer is closed")
        view = memoryview(data)
        while view:  # a regular file takes it all at once; loop for the general contract
            n = self._fh.write(view)
            if n is None:
                continue
            view = view[n:]


def write_table(
    path: str | Path, table: Mapping[str, np.ndarray], columns: Sequence[str] | None = None
) -> None:
    """Write a whole table (``columns`` order, default: the table's own order)."""
    cols = tuple(table.keys()) if columns is None else tuple(columns)
    with TableWriter(path, cols, flush_every=1 << 30) as w:
        w.append_columns(table)


def read_table(path: str | Path) -> Table:
    """Read a CSV table written by :class:`TableWriter` into float64 columns.

    A truncated last line (no ``\\n``: the writer was killed or is still writing) is ignored, as
    is a final line with the wrong number of fields. Integer columns (``seq``, ``mode``, flags)
    come back as float64 with integral values.

    Returns
    -------
    dict[str, np.ndarray]
        One float64 array of shape (rows,) per column, in file order.

    Raises
    ------
    ValueError
        If the file has no complete header line or a complete line that is not a valid row.
    """
    p = Path(path)
    raw = p.read_bytes()
    end = raw.rfind(b"\n")
    if end < 0:
        raise ValueError(f"{p}: no complete header line (empty or truncated file)")
    text = raw[: end + 1].decode("ascii")
    header, _, body = text.partition("\n")
    columns = [c.strip() for c in header.split(",")]
    if not all(columns) or len(set(columns)) != len(columns):
        raise ValueError(f"{p}: bad header {header!r}")
    lines = body.splitlines()
    # The last complete line may still be short if a foreign writer split lines; drop only it.
    if lines and lines[-1].count(",") != len(columns) - 1:
        lines.pop()
    if lines:
        try:
            data = np.loadtxt(
                io.StringIO("\n".join(lines)), delimiter=",", dtype=np.float64, ndmin=2
            )
        except ValueError as exc:
            raise ValueError(f"{p}: malformed row: {exc}") from exc
        if data.shape[1] != len(columns):
            raise ValueError(f"{p}: rows have {data.shape[1]} fields, header {len(columns)}")
    else:
        data = np.empty((0, len(columns)))
    return {c: np.ascontiguousarray(data[:, i]) for i, c in enumerate(columns)}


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
        if not any((p / "cars").glob("*.csv")):
            return "cars/ holds no telemetry (*.csv)"
        return None

    @classmethod
    def open(cls, path: str | Path) -> RunDirectory:
        """Open an existing run directory (ValueError if it is not one)."""
        return cls(path, create=False)

    # -- paths ---------------------------------------------------------------------------
    @property
    def scenario_path(self) -> Path:
        return self.path / SCENARIO_FILE

    @property
    def resolved_path(self) -> Path:
        return self.path / RESOLVED_FILE

    @property
    def metrics_path(self) -> Path:
        return self.path / METRICS_FILE

    @property
    def figures_dir(self) -> Path:
        return self.path / "figures"

    @property
    def log_dir(self) -> Path:
        return self.path / "log"

    def car_path(self, car_id: str) -> Path:
        return self.path / "cars" / f"{validate_id(car_id)}.csv"

    def link_path(self, src: str, dst: str) -> Path:
        return self.path / "links" / f"{validate_id(src)}__{validate_id(dst)}.csv"

    def timing_path(self, car_id: str) -> Path:
        return self.path / "timing" / f"{validate_id(car_id)}.csv"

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
        """Write ``metrics.json`` (atomically)."""
        write_json(self.metrics_path, metrics)

    def car_writer(self, car_id: str, flush_every: int = 1000) -> TableWriter:
        """Incremental writer of ``cars/<car_id>.csv`` (TELEMETRY_COLUMNS)."""
        return TableWriter(self.car_path(car_id), TELEMETRY_COLUMNS, flush_every)

    def link_writer(self, src: str, dst: str, flush_every: int = 1000) -> TableWriter:
        """Incremental writer of ``links/<src>__<dst>.csv`` (LINK_COLUMNS)."""
        return TableWriter(self.link_path(src, dst), LINK_COLUMNS, flush_every)

    def timing_writer(self, car_id: str, flush_every: int = 1000) -> TableWriter:
        """Incremental writer of ``timing/<car_id>.csv`` (TIMING_COLUMNS)."""
        return TableWriter(self.timing_path(car_id), TIMING_COLUMNS, flush_every)

    def write_telemetry(self, car_id: str, table: Mapping[str, np.ndarray]) -> None:
        """Write a whole telemetry table (TELEMETRY_COLUMNS, then ERROR_COLUMNS if present;
        other columns ignored). Atomic: a reader sees the old file or the new one."""
        cols = TELEMETRY_COLUMNS + tuple(c for c in ERROR_COLUMNS if c in table)
        path = self.car_path(car_id)
        tmp = path.with_suffix(".csv.tmp")
        write_table(tmp, table, cols)
        os.replace(tmp, path)

    def write_link(self, src: str, dst: str, table: Mapping[str, np.ndarray]) -> None:
        """Write a whole per-link sample log (LINK_COLUMNS)."""
        write_table(self.link_path(src, dst), table, LINK_COLUMNS)

    def write_timing(self, car_id: str, table: Mapping[str, np.ndarray]) -> None:
        """Write a whole loop-timing table (TIMING_COLUMNS)."""
        write_table(self.timing_path(car_id), table, TIMING_COLUMNS)

    # -- reading -------------------------------------------------------------------------
    def car_ids(self) -> list[str]:
        """Car ids with a telemetry file, sorted."""
        return sorted(p.stem for p in (self.path / "cars").glob("*.csv"))

    def read_telemetry(self) -> dict[str, Table]:
        """Every ``cars/<id>.csv``, keyed by car id."""
        return {cid: read_table(self.car_path(cid)) for cid in self.car_ids()}

    def read_links(self) -> dict[tuple[str, str], Table]:
        """Every ``links/<src>__<dst>.csv``, keyed by (src, dst)."""
        out: dict[tuple[str, str], Table] = {}
        for p in sorted((self.path / "links").glob("*.csv")):
            src, sep, dst = p.stem.partition("__")
            if sep and src and dst:
                out[(src, dst)] = read_table(p)
        return out

    def read_timing(self) -> dict[str, Table]:
        """Every ``timing/<id>.csv``, keyed by car id (empty for a one-process run)."""
        d = self.path / "timing"
        return {p.stem: read_table(p) for p in sorted(d.glob("*.csv"))} if d.is_dir() else {}

    def read_resolved(self) -> dict[str, Any] | None:
        """``scenario.resolved.json``, or None if absent."""
        return read_json(self.resolved_path) if self.resolved_path.exists() else None

    def read_metrics(self) -> dict[str, Any] | None:
        """``metrics.json``, or None if absent."""
        return read_json(self.metrics_path) if self.metrics_path.exists() else None


def tables_equal_length(table: Mapping[str, np.ndarray]) -> int:
    """Number of rows of a table; ValueError if its columns differ in length."""
    lengths = {len(np.asarray(v)) for v in table.values()}
    if len(lengths) > 1:
        raise ValueError(f"table columns have unequal lengths {sorted(lengths)}")
    return lengths.pop() if lengths else 0


def iter_chunks(table: Mapping[str, np.ndarray], size: int) -> Iterable[dict[str, np.ndarray]]:
    """Split a table into consecutive chunks of at most ``size`` rows."""
    n = tables_equal_length(table)
    for i in range(0, n, size):
        yield {k: np.asarray(v)[i : i + size] for k, v in table.items()}
