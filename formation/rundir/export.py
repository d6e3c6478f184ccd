"""``formation export RUN --csv [--out DIR]``: CSV copies of a run's tables.

The run directory's tables are plain Parquet that every tool reads (``docs/run-directory.md``);
this writes, for the tools that want text, ``DIR/cars/<id>.csv``, ``DIR/links/<src>__<dst>.csv``
and ``DIR/timing/<id>.csv`` (default ``DIR``: ``RUN/csv``).

CSV format: one header line of column names, then one line per row, comma separated, numbers as
``%.15g`` (``%.17g`` for time stamps, whose names start with ``t_``, so run-clock stamps far from
the epoch keep sub-microsecond resolution), ``nan`` for a missing value, ``\\n`` line ends.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from formation.rundir.directory import RunDirectory, read_table

_DEFAULT_FMT = "%.15g"
_TIME_FMT = "%.17g"


def column_format(name: str) -> str:
    """printf format of a column: ``%.17g`` for time stamps (``t_*``), ``%.15g`` otherwise.

    15 significant digits keep round-off-level errors readable (a leader 4 m from the origin
    tracks its reference to ~1e-13 m: ``%.9g`` would round that to 1e-8 m).
    """
    return _TIME_FMT if name.startswith("t_") else _DEFAULT_FMT


def format_rows(data: np.ndarray, fmts: Sequence[str]) -> str:
    """Format a 2-D array (rows, columns) as CSV lines, each ending in ``\\n``."""
    if data.ndim != 2 or data.shape[1] != len(fmts):
        raise ValueError(f"expected a (rows, {len(fmts)}) array, got shape {data.shape}")
    if data.shape[0] == 0:
        return ""
    line = ",".join(fmts) + "\n"
    # One C-level printf per row over Python floats: as fast as np.savetxt, without its checks.
    return "".join([line % row for row in map(tuple, data.tolist())])


def write_csv(path: str | Path, table: dict[str, np.ndarray]) -> None:
    """Write one table as CSV (atomically: a ``.tmp`` file renamed)."""
    cols = list(table)
    data = np.column_stack([table[c] for c in cols]) if cols else np.empty((0, 0))
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "w", encoding="ascii", newline="") as fh:
        fh.write(",".join(cols) + "\n")
        fh.write(format_rows(data.reshape(-1, len(cols)), [column_format(c) for c in cols]))
    os.replace(tmp, p)


def export_csv(run_dir: str | Path, out: str | Path | None = None) -> list[Path]:
    """Write every table of ``run_dir`` as CSV under ``out`` (default ``run_dir/csv``).

    Returns the files written. ValueError if ``run_dir`` is not a run directory.
    """
    run = RunDirectory.open(run_dir)
    dest = Path(out) if out is not None else run.path / "csv"
    written: list[Path] = []
    for table in run.table_paths():
        target = dest / table.parent.name / (table.name.removesuffix(".parquet") + ".csv")
        target.parent.mkdir(parents=True, exist_ok=True)
        write_csv(target, read_table(table))
        written.append(target)
    return written
