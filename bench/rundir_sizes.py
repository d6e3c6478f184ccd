"""Where the bytes of a run directory go, against the CSV run directory of the same run.

``python -m bench.bench_rundir --sizes RUN [RUN ...] [--columns]``. For each run directory:
the bytes of each part (cars/, links/, timing/, recording.mcap, figures/, log/, the rest), the
same tables written as CSV by ``formation export RUN --csv`` (into a temporary directory), and
the ratio of the whole run directory to its CSV form (the tables as CSV, recording.mcap left
out: earlier CSV run directories had no recording), also without the recording.
``--columns``: per table, per column the compressed bytes on disk (Parquet column-chunk
metadata) and how the codec stored it (``formation/rundir/table_codec.py``).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pyarrow.parquet as pq

from formation.rundir import table_codec as codec
from formation.rundir.directory import RECORDING_FILE, RunDirectory
from formation.rundir.export import export_csv

_PARTS = ("cars", "links", "timing", RECORDING_FILE, "figures", "log")
_EXPORTS = ("csv", "parquet")  # export directories inside a run: not part of the run


def _bytes(p: Path) -> int:
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else 0


def breakdown(run_dir: Path) -> dict[str, int]:
    """Bytes per part of a run directory ("rest": scenario and metrics files etc.)."""
    out = {name: _bytes(run_dir / name) for name in _PARTS}
    total = sum(_bytes(p) for p in run_dir.iterdir() if p.name not in _EXPORTS)
    out["rest"] = total - sum(out.values())
    out["total"] = total
    return out


def csv_bytes(run_dir: Path) -> dict[str, int]:
    """Bytes of the tables as CSV (``formation export --csv``), per table directory."""
    with tempfile.TemporaryDirectory() as tmp:
        export_csv(run_dir, tmp)
        return {sub: _bytes(Path(tmp) / sub) for sub in ("cars", "links", "timing")}


def column_report(table: Path) -> list[str]:
    """One line per column: stored bytes, bytes per row, how it is stored."""
    f = pq.ParquetFile(table)
    md = f.metadata
    sizes: dict[str, int] = {}
    dictionary: set[str] = set()
    for rg in range(md.num_row_groups):
        for c in range(md.num_columns):
            col = md.row_group(rg).column(c)
            sizes[col.path_in_schema] = sizes.get(col.path_in_schema, 0) + col.total_compressed_size
            if "RLE_DICTIONARY" in col.encodings:
                dictionary.add(col.path_in_schema)
    info = codec.codec_info(pq.read_schema(table).empty_table()) or {}
    rows = max(md.num_rows, 1)
    lines = [f"  {table.parent.name}/{table.name}: {md.num_rows} rows, "
             f"{table.stat().st_size} bytes"]
    for name in info.get("columns", list(sizes)):
        if name in info.get("same_as", {}):
            lines.append(f"    {name:18s} {0:10d}  {0:5.2f} B/row  same as {info['same_as'][name]}")
            continue
        k = info.get("delta", {}).get(name, 0)
        how = f"delta {k}" if k else ("float64 dictionary" if name in dictionary else "float64")
        size = sizes.get(codec.stored_name(name, k), sizes.get(name, 0))
        lines.append(f"    {name:18s} {size:10d}  {size / rows:5.2f} B/row  {how}")
    return lines


def report(run_dir: str | Path, columns: bool = False) -> list[str]:
    """The size report of one run directory (see the module docstring)."""
    run = RunDirectory.open(run_dir)
    parts = breakdown(run.path)
    csv = csv_bytes(run.path)
    tables = sum(parts[s] for s in ("cars", "links", "timing"))
    csv_total = parts["total"] - tables - parts[RECORDING_FILE] + sum(csv.values())
    lines = [f"{run.path}"]
    for name in (*_PARTS, "rest"):
        extra = f"   (CSV {csv[name]:>12,d}, ratio {parts[name] / csv[name]:.3f})" \
            if name in csv and csv[name] else ""
        lines.append(f"  {name:15s} {parts[name]:>12,d}{extra}")
    no_rec = (parts["total"] - parts[RECORDING_FILE]) / csv_total
    lines.append(f"  {'total':15s} {parts['total']:>12,d}   CSV run directory {csv_total:>12,d}"
                 f"   ratio {parts['total'] / csv_total:.3f}"
                 f"   (without recording.mcap {no_rec:.3f})")
    if columns:
        for table in run.table_paths():
            if table.is_file():
                lines += column_report(table)
    return lines
