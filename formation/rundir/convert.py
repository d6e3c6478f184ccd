"""``formation convert RUN``: rewrite a run directory of an older version in today's table form.

Every table whose stored form differs from what this version writes (the old compact codec,
``formation/rundir/legacy.py``; integer columns stored as float64; no unit metadata) is
rewritten in place as plain Parquet with its declared dtypes (``formation/rundir/tables.py``).
Each file is written under a temporary name, read back and compared with the table it replaces,
bit for bit (float64 columns by their bit patterns, int64 columns by value), and only then
renamed over it: a conversion that fails leaves the old file as it was. Leftover part files of
an interrupted recording are merged first. Converting a run directory twice changes nothing the
second time. The caller writes ``meta.json`` afterwards (``formation/cli/tools.py``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from formation.rundir.directory import RunDirectory, read_arrow, to_arrow, write_arrow
from formation.rundir.tables import table_kind
from linklog.column import Column


def _target(path: Path, table: pa.Table) -> pa.Table:
    """`table` in this version's form: file order, declared columns with their dtypes."""
    kind = table_kind(path.parent.name)
    specs: list[Column | str] = []
    for name in table.column_names:
        declared = kind.column(name)
        specs.append(declared if declared is not None else name)
    data = {n: np.asarray(table[n].to_numpy(), dtype=np.float64) for n in table.column_names}
    return to_arrow(data, specs)


def _same_values(a: pa.Table, b: pa.Table) -> str | None:
    """None if `a` and `b` hold the same columns and values bit for bit, else what differs."""
    if a.column_names != b.column_names or a.num_rows != b.num_rows:
        return "columns or rows differ"
    for name in a.column_names:
        x = np.ascontiguousarray(a[name].to_numpy(), dtype=np.float64)
        y = np.ascontiguousarray(b[name].to_numpy(), dtype=np.float64)
        if x.view(np.int64).tobytes() != y.view(np.int64).tobytes():
            return f"column {name!r} differs"
    return None


def convert_table(path: str | Path) -> bool:
    """Rewrite one table file in this version's form if it is not; True if it was rewritten.

    ValueError naming the file if it cannot be converted exactly (the file is kept).
    """
    p = Path(path)
    old = read_arrow(p)
    try:
        new = _target(p, old)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}; the file is kept as it was") from None
    if pq.read_schema(p).equals(new.schema, check_metadata=True):
        return False
    tmp = p.with_name(p.name + ".converting")
    try:
        write_arrow(tmp, new)
        problem = _same_values(old, pq.read_table(tmp))
        if problem is not None:
            raise ValueError(f"{p}: the converted table does not read back the same "
                             f"({problem}); the file is kept as it was")
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
    return True


def convert_run(path: str | Path) -> list[Path]:
    """Convert every table of the run directory `path`; the files rewritten.

    ValueError if `path` is not a run directory or a table cannot be converted exactly.
    """
    run = RunDirectory.open(path)
    run.consolidate()
    return [p for p in run.table_paths() if convert_table(p)]


__all__ = ["convert_run", "convert_table"]
