"""Lossless compact storage of the run tables' float64 columns in Parquet.

A run table is a set of float64 columns, most of them smooth signals sampled at 1 kHz with full
mantissas (positions, observer states, inputs). Parquet has no delta encoding for floats, and
zstd over BYTE_STREAM_SPLIT leaves ~5.7 bytes per value of such a column, because the low mantissa
bytes change at every sample. This module stores, per column, whichever of these is smallest,
and restores the exact float64 bit patterns on reading:

- **same as**: a column bit-identical to an earlier one (``x_meas_m`` = ``x_m`` without sensor
  noise, ``err_global_m`` = ``err_local_m`` for the first follower) is not stored at all;
- **integral**: integer-valued columns (``seq``, ``mode``, flags; NaN allowed) stay float64,
  dictionary-encoded;
- **delta k** (k = 0..3): the column's IEEE-754 bit patterns as int64, differenced k times with
  wrap-around integer arithmetic (exact and invertible for every value, NaN, inf and -0.0
  included), stored BYTE_STREAM_SPLIT. For a smooth signal the k-th difference of the bit
  patterns is small (its high bytes are zero), which zstd then stores in ~2-4 bytes per value.
  k is the one whose differences compress smallest with a fast zstd level (tried for each k).

A delta column is stored under the name :func:`stored_name` gives it (``x_m`` as
``x_m.bits_d2``), so that a tool reading the file directly never mistakes its integers for the
signal. The choices are recorded in the Parquet schema metadata key ``formation.codec`` (JSON: codec
version, the column order, ``same_as`` and ``delta``); a file without it (part files of a
recording, runs of earlier versions) is plain float64 and read as it is. Readers go through
:func:`decode` (``formation.rundir.directory.read_arrow``), so every reader in the project sees the
plain float64 table; other tools can read a plain copy written by ``formation export RUN --parquet``
(or CSV, ``--csv``), and ``FORMATION_PLAIN_TABLES`` makes a run write plain tables instead
(``formation.rundir.directory.RunDirectory(plain=True)``).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pyarrow as pa

CODEC_KEY = b"formation.codec"
CODEC_VERSION = 1
MAX_DELTA_ORDER = 3
_ZSTD = pa.Codec("zstd", compression_level=1)


def stored_name(name: str, k: int) -> str:
    """The stored column name of ``name`` under delta order ``k`` (``name`` itself for k = 0)."""
    return f"{name}.bits_d{k}" if k else name


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def _integral(a: np.ndarray) -> bool:
    f = a[np.isfinite(a)]
    return bool(np.all(f == np.round(f)))


def _delta(bits: np.ndarray, k: int) -> np.ndarray:
    """k-th differences of int64 ``bits`` (the first k values kept), wrap-around arithmetic."""
    d = bits.copy()
    for _ in range(k):
        d[1:] = d[1:] - d[:-1]
    return d


def _undelta(d: np.ndarray, k: int) -> np.ndarray:
    """Inverse of :func:`_delta` (k running sums, wrap-around)."""
    out = np.array(d, dtype=np.int64, copy=True)
    for _ in range(k):
        np.cumsum(out, out=out)
    return out


def _cost(d: np.ndarray) -> int:
    """Bytes of ``d`` after BYTE_STREAM_SPLIT and zstd level 1 (a proxy of the stored size)."""
    split = np.ascontiguousarray(d.view(np.uint8).reshape(-1, 8).T)
    return len(_ZSTD.compress(split.tobytes()))


def _best_order(bits: np.ndarray) -> tuple[int, np.ndarray]:
    """The delta order 0..MAX_DELTA_ORDER whose differences compress best (by :func:`_cost`)."""
    best_k, best_d, best_cost = 0, bits, _cost(bits)
    for k in range(1, MAX_DELTA_ORDER + 1):
        d = _delta(bits, k)
        cost = _cost(d)
        if cost < best_cost:
            best_k, best_d, best_cost = k, d, cost
    return best_k, best_d


def encode(table: pa.Table, plain: bool = False) -> tuple[pa.Table, list[str], list[str]]:
    """The stored form of a float64 table: (table, dictionary columns, split columns).

    The returned table carries the ``formation.codec`` metadata; pass the two column lists to
    ``pyarrow.parquet.write_table`` (``use_dictionary``, ``use_byte_stream_split``). ``plain``:
    the table itself (no metadata), integral columns dictionary-encoded, the others split.
    """
    if plain:
        integral = [n for n in table.column_names
                    if _integral(np.asarray(table[n].to_numpy(), dtype=np.float64))]
        return (table.replace_schema_metadata(None), integral,
                [n for n in table.column_names if n not in integral])
    names = list(table.column_names)
    seen: dict[bytes, str] = {}
    same_as: dict[str, str] = {}
    delta: dict[str, int] = {}
    arrays: list[pa.Array] = []
    stored: list[str] = []
    dictionary: list[str] = []
    split: list[str] = []
    for name in names:
        a = np.ascontiguousarray(table[name].to_numpy(), dtype=np.float64)
        key = a.tobytes()
        if key in seen:
            same_as[name] = seen[key]
            continue
        seen[key] = name
        if _integral(a):
            stored.append(name)
            arrays.append(pa.array(a, type=pa.float64()))
            dictionary.append(name)
            continue
        k, d = _best_order(_bits(a))
        stored.append(stored_name(name, k))
        if k == 0:
            arrays.append(pa.array(a, type=pa.float64()))
        else:
            delta[name] = k
            arrays.append(pa.array(d, type=pa.int64()))
        split.append(stored[-1])
    meta = {"version": CODEC_VERSION, "columns": names, "same_as": same_as, "delta": delta}
    out = pa.table(arrays, names=stored).replace_schema_metadata(
        {CODEC_KEY: json.dumps(meta, separators=(",", ":")).encode()})
    return out, dictionary, split


def codec_info(table: pa.Table) -> dict[str, Any] | None:
    """The ``formation.codec`` metadata of a stored table, or None for a plain table."""
    md = table.schema.metadata or {}
    raw = md.get(CODEC_KEY)
    if raw is None:
        return None
    info = json.loads(raw)
    if not isinstance(info, dict) or info.get("version") != CODEC_VERSION:
        raise ValueError(f"unknown table codec {info!r} (this version reads {CODEC_VERSION})")
    return info


def decode(table: pa.Table) -> pa.Table:
    """The plain float64 table (every column, original order) of a stored table.

    A table without codec metadata is returned as it is. ValueError if the metadata does not
    match the stored columns.
    """
    info = codec_info(table)
    if info is None:
        return table
    names, same_as, delta = info["columns"], info["same_as"], info["delta"]
    stored = set(table.column_names)
    cols: dict[str, pa.Array] = {}
    for name in names:
        if name in same_as:
            continue
        k = int(delta.get(name, 0))
        # files written before stored_name() keep a delta column under its own name
        column = stored_name(name, k) if stored_name(name, k) in stored else name
        if column not in stored:
            raise ValueError(f"stored table lacks column {name!r} named by its codec")
        col = table[column]
        if k:
            bits = _undelta(np.asarray(col.to_numpy(), dtype=np.int64), k)
            cols[name] = pa.array(bits.view(np.float64), type=pa.float64())
        else:
            cols[name] = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    for name, src in same_as.items():
        if src not in cols:
            raise ValueError(f"codec: column {name!r} is the same as missing {src!r}")
        cols[name] = cols[src]
    return pa.table([cols[n] for n in names], names=names)
