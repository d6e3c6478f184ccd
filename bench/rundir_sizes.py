"""Where the bytes of a run directory go, against the same run with its tables as CSV.

    .venv/bin/python -m bench.rundir_sizes [--duration S] [--keep DIR] [--columns]
    .venv/bin/python -m bench.rundir_sizes RUN [RUN ...] [--columns]

Without RUN it makes the two run directories the run-directory format is judged on, the paper
pair distributed (``formation run scenarios/paper.toml``: one process per car, real time, with
loop-timing tables) and the 21-car chain in one process (``formation run scenarios/chain20.toml
--inprocess``), in a temporary directory (``--keep DIR``: there, kept), at their full 40 s
(``--duration S`` shortens both: a quick check, not the figure). For each run directory it
prints the bytes of each part (cars/, links/, timing/, recording.mcap, figures/, log/, the
rest), the same tables as CSV (``formation export RUN --csv``, into a temporary directory), and
three ratios: the tables against their CSV (like for like; the format's goal: at most 0.35),
the whole run directory against the same directory with CSV tables and no recording.mcap, and
the whole run directory against its tables as CSV.
``--columns``: per table, per column the compressed bytes on disk (Parquet column-chunk
metadata), bytes per row and the encodings. Sizes only: nothing here is timed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow.parquet as pq

from formation.rundir.directory import RECORDING_FILE, RunDirectory
from formation.rundir.export import export_csv

_PARTS = ("cars", "links", "timing", RECORDING_FILE, "figures", "log")
_EXPORTS = ("csv",)  # export directories inside a run: not part of the run
_GOAL = 0.35
_ROOT = Path(__file__).resolve().parents[1]


def _bytes(p: Path) -> int:
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else 0


def breakdown(run_dir: Path) -> dict[str, int]:
    """Bytes per part of a run directory ("rest": scenario, metrics and meta files etc.)."""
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
    """One line per column: stored bytes, bytes per row, its encodings."""
    md = pq.ParquetFile(table).metadata
    sizes: dict[str, int] = {}
    encodings: dict[str, set[str]] = {}
    for rg in range(md.num_row_groups):
        for c in range(md.num_columns):
            col = md.row_group(rg).column(c)
            name = col.path_in_schema
            sizes[name] = sizes.get(name, 0) + col.total_compressed_size
            encodings.setdefault(name, set()).update(col.encodings)
    rows = max(md.num_rows, 1)
    lines = [f"  {table.parent.name}/{table.name}: {md.num_rows} rows, "
             f"{table.stat().st_size} bytes"]
    for name, size in sizes.items():
        lines.append(f"    {name:22s} {size:10d}  {size / rows:5.2f} B/row  "
                     f"{', '.join(sorted(encodings[name]))}")
    return lines


def report(run_dir: str | Path, columns: bool = False) -> tuple[list[str], float]:
    """The size report of one run directory (module docstring) and its tables-to-CSV ratio."""
    run = RunDirectory.open(run_dir)
    parts = breakdown(run.path)
    csv = csv_bytes(run.path)
    tables = sum(parts[s] for s in ("cars", "links", "timing"))
    csv_tables = sum(csv.values())
    csv_total = parts["total"] - tables - parts[RECORDING_FILE] + csv_tables
    lines = [f"{run.path}"]
    for name in (*_PARTS, "rest"):
        extra = f"   (CSV {csv[name]:>12,d}, ratio {parts[name] / csv[name]:.3f})" \
            if name in csv and csv[name] else ""
        lines.append(f"  {name:15s} {parts[name]:>12,d}{extra}")
    ratio = tables / csv_tables
    lines.append(f"  {'tables':15s} {tables:>12,d}   as CSV {csv_tables:>12,d}   ratio "
                 f"{ratio:.3f}   (goal <= {_GOAL})")
    no_rec = (parts["total"] - parts[RECORDING_FILE]) / csv_total
    lines.append(f"  {'total':15s} {parts['total']:>12,d}   CSV run directory {csv_total:>12,d}"
                 f"   ratio {parts['total'] / csv_total:.3f}"
                 f"   (without recording.mcap {no_rec:.3f})")
    lines.append(f"  {'run directory':15s} {parts['total']:>12,d}   against its tables as CSV "
                 f"{csv_tables:>12,d}   ratio {parts['total'] / csv_tables:.3f}")
    if columns:
        for table in run.table_paths():
            if table.is_file():
                lines += column_report(table)
    return lines, ratio


def make_runs(root: Path, duration_s: float | None) -> list[Path]:
    """The paper pair distributed and chain20 in one process, under `root`."""
    runs = [("paper-distributed", "paper.toml", []),
            ("chain20-inprocess", "chain20.toml", ["--inprocess"])]
    out = []
    for name, scenario, extra in runs:
        target = root / name
        cmd = [sys.executable, "-m", "formation", "run", str(_ROOT / "scenarios" / scenario),
               "--out", str(target), "--quiet", *extra]
        if duration_s is not None:
            cmd += ["--duration", repr(duration_s)]
        print(f"running: {' '.join(cmd[2:])}", flush=True)
        rc = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            check=False).returncode
        if rc != 0:
            print(f"  exit {rc}: the sizes below are of what it wrote", flush=True)
        out.append(target)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="*", metavar="RUN", help="run directories (default: make "
                    "the paper pair distributed and chain20 in one process)")
    ap.add_argument("--duration", type=float, default=None,
                    help="shorten the runs it makes (s): a quick check only")
    ap.add_argument("--keep", metavar="DIR", default=None, help="make the runs here, keep them")
    ap.add_argument("--columns", action="store_true", help="per-column bytes and encodings")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        runs = [Path(r) for r in args.runs] or make_runs(
            Path(args.keep) if args.keep else Path(tmp), args.duration)
        worst = 0.0
        for run_dir in runs:
            lines, ratio = report(run_dir, args.columns)
            print("\n".join(lines), flush=True)
            worst = max(worst, ratio)
    print(f"largest tables-to-CSV ratio: {worst:.3f} (goal <= {_GOAL})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
