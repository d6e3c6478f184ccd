"""The results table of a sweep: one row per job (``DIR/results.parquet`` and ``results.csv``).

Plain Parquet (zstd), one row per job, the parameters as columns, so pandas, polars and DuckDB
query it as it is (docs/scenarios.md). Columns, in order (one tidy table, OMNeT++/Hydra practice:
parameters recorded per run, never decoded from file names):

- ``job`` (str), ``seed`` (int), then every swept path (its values as given; a path whose
  values mix types, numbers and words say, as their TOML text), ``exit_code`` (int; -1: never
  run, or failed without a run directory);
- per car ``cars.<id>.<field>`` for ``RESULT_CAR_FIELDS`` that the car's role has (a leader
  has no global error: no column) and, in a real-time sweep only, ``realtime.<id>.<field>`` for
  ``RESULT_REALTIME_FIELDS``;
- per link ``links.<src>-><dst>.<field>`` for ``RESULT_LINK_FIELDS``.

A job without ``metrics.json`` (failed early) has nulls in its metric columns; the names are
``metrics.json``'s own paths (``formation.analysis.metrics_model`` documents each field). A job
whose ``metrics.json`` has another schema version is an error naming the file.

The table is a function of the sweep and the jobs' run directories alone (no wall times, no
host names: those are in each ``job.json``), so every executor and every rerun of the same
sweep writes it bit for bit the same.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from formation.analysis.metrics_file import read_metrics
from formation.analysis.metrics_model import ROLES, CarMetrics, declared
from formation.rundir.directory import read_json
from formation.scenario.toml_out import dumps_value
from formation.sweep.spec import Sweep

RESULTS_PARQUET = "results.parquet"
RESULTS_CSV = "results.csv"

RESULT_CAR_FIELDS = ("rms_error_m", "max_error_m", "rms_error_last10s_m", "max_error_blend_m",
                     "global_rms_error_m")
RESULT_REALTIME_FIELDS = ("late_fraction", "lag_p99_s", "lag_max_s")  # real-time sweeps only
RESULT_LINK_FIELDS = ("samples", "lost", "loss_ratio", "latency_p50_s", "latency_p99_s",
                      "stale_s")


def _has(car: CarMetrics, name: str) -> bool:
    """The field exists for the car's role (``x-roles`` in the model)."""
    roles = declared(CarMetrics, name, ROLES)
    return roles is None or car.role in roles


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def job_row(sweep: Sweep, out: Path, job: Any) -> dict[str, Any]:
    """The results row of one job (metrics columns from its ``metrics.json``)."""
    run = out / "runs" / job.name
    row: dict[str, Any] = {"job": job.name, "seed": job.seed}
    row.update(job.values)
    info = read_json(run / "job.json") if (run / "job.json").is_file() else {}
    row["exit_code"] = int(info.get("exit_code", -1))
    metrics = read_metrics(run)
    if metrics is None:
        return row
    for cid, car in metrics.cars.items():
        for f in RESULT_CAR_FIELDS:
            if _has(car, f):
                row[f"cars.{cid}.{f}"] = _num(getattr(car, f))
    for cid, rt in (metrics.realtime.cars.items() if metrics.realtime is not None else ()):
        for f in RESULT_REALTIME_FIELDS:  # present for --clock real only
            row[f"realtime.{cid}.{f}"] = _num(getattr(rt, f))
    for name, link in metrics.links.items():
        for f in RESULT_LINK_FIELDS:
            row[f"links.{name}.{f}"] = _num(getattr(link, f))
    return row


def _column(values: list[Any]) -> pa.Array:
    """A parameter column: Arrow's own type for values of one kind, else their TOML text."""
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return pa.array([None if v is None else dumps_value(v) for v in values], pa.string())


def collect(sweep: Sweep, out: str | Path) -> pa.Table:
    """Every job's row (jobs in order; columns the union, in first-seen order)."""
    rows = [job_row(sweep, Path(out), j) for j in sweep.jobs]
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    data = {c: [r.get(c) for r in rows] for c in cols}
    swept = {p for j in sweep.jobs for p in j.values}  # a swept path keeps its values' type
    arrays = []
    for c in cols:
        vals = data[c]
        if c not in swept and (c.startswith(("cars.", "links.", "realtime.")) or c == "wall_s"):
            arrays.append(pa.array(vals, type=pa.float64()))
        else:
            arrays.append(_column(vals))
    return pa.table(arrays, names=cols)


def write_results(table: pa.Table, out: str | Path) -> tuple[Path, Path]:
    """Write ``results.parquet`` (zstd) and ``results.csv`` (``%.15g``, empty for null)."""
    out = Path(out)
    pq_path, csv_path = out / RESULTS_PARQUET, out / RESULTS_CSV
    tmp = pq_path.with_name(pq_path.name + ".tmp")
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(pq_path)
    tmp = csv_path.with_name(csv_path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(table.column_names)
        for row in table.to_pylist():
            w.writerow(["" if v is None else (f"{v:.15g}" if isinstance(v, float) else v)
                        for v in row.values()])
    tmp.replace(csv_path)
    return pq_path, csv_path


def read_results(out: str | Path) -> pa.Table:
    """``DIR/results.parquet`` as Arrow."""
    return pq.read_table(Path(out) / RESULTS_PARQUET)
