"""Read-only decoder of the compact table codec that run directories used to be written in.

Run directories written before tables became plain Parquet store most float64 columns of
``cars/``, ``links/`` and ``timing/`` as integer differences of their IEEE-754 bit patterns
(``x_m`` as the int64 column ``x_m.bits_d3``), leave out a column that equals an earlier one,
and record how in the Parquet schema metadata key ``formation.codec`` (JSON: ``version`` 1,
``columns`` in their order, ``same_as``: column -> the earlier column it equals, ``delta``:
column -> k, the number of times its bit patterns were differenced with wrap-around int64
arithmetic). Such a file is read by :func:`decode` (``formation.rundir.directory.read_arrow``
calls it on every file), which restores the exact float64 values, so ``formation.open_run`` and
every reader of the project open those run directories as they are. ``formation convert RUN``
rewrites their tables as plain Parquet (``formation/rundir/convert.py``), for every other tool.
Nothing writes this form any more.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pyarrow as pa

CODEC_KEY = b"formation.codec"
CODEC_VERSION = 1


def codec_info(table: pa.Table) -> dict[str, Any] | None:
    """The ``formation.codec`` metadata of a table, or None for a plain one.

    ValueError for metadata this version cannot decode (another codec version, not JSON).
    """
    raw = (table.schema.metadata or {}).get(CODEC_KEY)
    if raw is None:
        return None
    try:
        info = json.loads(raw)
    except ValueError:
        info = None
    if not isinstance(info, dict) or info.get("version") != CODEC_VERSION:
        raise ValueError(f"unknown table codec {raw[:80]!r} (this version decodes version "
                         f"{CODEC_VERSION} of the old compact form only)")
    return info


def _undelta(d: np.ndarray, k: int) -> np.ndarray:
    """The int64 values whose k-th wrap-around differences are `d` (k running sums)."""
    out = np.array(d, dtype=np.int64, copy=True)
    for _ in range(k):
        np.cumsum(out, out=out)
    return out


def _stored(names: set[str], name: str, k: int) -> str:
    """The stored column of `name` at delta order `k` (the earliest files used the name)."""
    suffixed = f"{name}.bits_d{k}"
    return suffixed if k and suffixed in names else name


def decode(table: pa.Table) -> pa.Table:
    """The plain float64 table (every column, original order) of a table in the old compact
    form; any other table is returned as it is.

    ValueError if the metadata names a column the table lacks.
    """
    info = codec_info(table)
    if info is None:
        return table
    names = list(info["columns"])
    same_as: dict[str, str] = dict(info.get("same_as", {}))
    delta: dict[str, int] = {n: int(k) for n, k in info.get("delta", {}).items()}
    stored = set(table.column_names)
    cols: dict[str, pa.Array] = {}
    for name in names:
        if name in same_as:
            continue
        k = delta.get(name, 0)
        column = _stored(stored, name, k)
        if column not in stored:
            raise ValueError(f"old compact table lacks column {name!r} named by its metadata")
        chunked = table[column]
        if k:
            bits = _undelta(np.asarray(chunked.to_numpy(), dtype=np.int64), k)
            cols[name] = pa.array(bits.view(np.float64), type=pa.float64())
        else:
            cols[name] = chunked.combine_chunks()
    for name, src in same_as.items():
        if src not in cols:
            raise ValueError(f"old compact table: column {name!r} equals {src!r}, which it "
                             f"lacks")
        cols[name] = cols[src]
    return pa.table([cols[n] for n in names], names=names)


__all__ = ["CODEC_KEY", "CODEC_VERSION", "codec_info", "decode"]
