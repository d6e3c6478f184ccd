"""The Python API for notebooks: load a scenario, run it, open what a run or a sweep wrote.

    import formation
    scn = formation.load_scenario("scenarios/jitter_loss.toml", scenario__duration_s=8.0,
                                  **{"links.0.impairment.loss.p": 0.1})
    result = formation.run(scn, clock="inprocess")        # -> RunResult
    with formation.open_run(result.path) as run:          # lazy; tables read when asked for
        df = run.telemetry("F1").to_pandas()              # Arrow tables: pandas, polars, DuckDB
        run.metrics.cars["F1"].rms_error_m                # metrics.json, typed (Metrics)
    sweep = formation.open_sweep("sweeps/jl")             # results table + its runs

The shape follows xarray's ``open_dataset``/``load_dataset``: the path comes first, options are
keyword-only, the lazy :func:`open_run` is also a context manager, the eager :func:`load_run`
reads every table at once, and the objects have a short, informative repr. Overrides use the
dotted paths of ``formation sweep --set`` (``formation/scenario/overrides.py``); in a keyword
argument, a double underscore stands for the dot (``cars__F1__delay_s=0.3``).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from bus.closing import Closing
from formation.analysis.metrics_file import read_metrics
from formation.analysis.metrics_model import Metrics
from formation.launch.inprocess import run_inprocess
from formation.rundir.directory import RunDirectory, default_run_path, read_arrow
from formation.scenario.document import Scenario, as_scenario
from formation.scenario.document import load_scenario as _load_file
from formation.scenario.overrides import scenario_with
from formation.scenario.toml_out import dumps_toml
from formation.settings import load_settings
from formation.sweep.results import read_results
from formation.sweep.spec import load_spec

CLOCKS = ("inprocess", "real", "virtual")


def load_scenario(path: str | Path, /, **overrides: Any) -> Scenario:
    """A scenario file, validated, with dotted-path ``overrides`` applied.

    ``load_scenario("s.toml", scenario__duration_s=8)`` or
    ``load_scenario("s.toml", **{"links.0.impairment.loss.p": 0.05})``. Raises
    ``formation.scenario.document.ScenarioError`` naming the file, the path and the problem.
    """
    if not overrides:
        return _load_file(path)
    ov = {k.replace("__", ".") if "." not in k else k: v for k, v in overrides.items()}
    scn, _ = scenario_with(path, ov)
    return scn


@dataclass(frozen=True)
class RunResult:
    """What :func:`run` returns: the run directory, the exit code and the metrics (None when
    the run wrote none)."""

    path: Path
    exit_code: int
    metrics: Metrics | None

    @property
    def ok(self) -> bool:
        return self.exit_code == 0

    def open(self) -> Run:
        """The run directory, opened (:func:`open_run`)."""
        return open_run(self.path)

    def __repr__(self) -> str:
        return f"RunResult(path={str(self.path)!r}, exit_code={self.exit_code})"


def run(
    scenario: Scenario | str | Path,
    /,
    *,
    clock: str = "inprocess",
    out: str | Path | None = None,
    duration_s: float | None = None,
    plots: bool = True,
) -> RunResult:
    """Run a scenario and return its :class:`RunResult`.

    ``scenario``, ``duration_s`` and ``plots`` as for
    :func:`formation.launch.inprocess.run_inprocess` (``plots``: in-process runs only; distributed
    runs always draw the figures).

    Parameters
    ----------
    clock : ``"inprocess"`` (every car in this process, simulated time: fast, deterministic),
        ``"real"`` (``formation run``: one process per car on Zenoh, real time) or
        ``"virtual"`` (one process per car on a virtual clock, where available)
    out : the run directory (default ``runs/<name>-<YYYYmmdd-HHMMSS>``)

    An in-process run reads this process's ``FORMATION_*`` environment (`formation.settings`; a
    bad value raises ``formation.settings.SettingsError``); a distributed run's processes read
    theirs.
    """
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    scn = as_scenario(scenario)

    target = Path(out) if out is not None else default_run_path(scn.name)
    if clock == "inprocess":

        load_settings()  # none applies in one process, but a bad one is refused as by the CLI
        path = run_inprocess(scn, target, duration_s=duration_s, plots=plots)
        return RunResult(Path(path), 0, read_metrics(path))
    with tempfile.TemporaryDirectory(prefix="formation-run-") as tmp:
        if scn.source is not None:
            file = Path(scn.source)
        else:  # built with overrides: write it out for the car processes
            file = Path(tmp) / f"{scn.name}.toml"
            file.write_text(dumps_toml(scn.resolved_dict(), ["written by formation.run()"]),
                            encoding="utf-8")
        cmd = [sys.executable, "-m", "formation", "run", str(file), "--out", str(target),
               "--quiet", "--clock", clock]
        if duration_s is not None:
            cmd += ["--duration", repr(float(duration_s))]
        rc = subprocess.run(cmd, stdin=subprocess.DEVNULL, check=False).returncode
    metrics = read_metrics(target) if target.is_dir() else None
    return RunResult(target, rc, metrics)


class Run(Closing):
    """An opened run directory: its tables as Arrow (read when first asked for), its metrics.

    Use :func:`open_run` (lazy) or :func:`load_run` (eager). Tables: :meth:`telemetry`,
    :meth:`link`, :meth:`timing`; every one at once: :attr:`tables`. ``close()`` (or leaving a
    ``with`` block) drops the cached tables.
    """

    def __init__(self, path: str | Path) -> None:
        self._dir = RunDirectory.open(path)
        self.path = self._dir.path
        self.scenario: dict[str, Any] = self._dir.read_resolved() or {}
        self._metrics: Metrics | None = None
        self._cache: dict[str, pa.Table] = {}
        self._closed = False

    @property
    def metrics(self) -> Metrics | None:
        """``metrics.json`` (`formation.analysis.metrics_model.Metrics`), read when first asked
        for; None if the run wrote none. A file of another schema version raises
        ``formation.analysis.metrics_file.MetricsFileError`` (the tables stay readable)."""
        if self._metrics is None:
            self._metrics = read_metrics(self._dir)
        return self._metrics

    # -- what is there ---------------------------------------------------------------------
    @property
    def cars(self) -> list[str]:
        """Car ids with a telemetry table, sorted."""
        return self._dir.car_ids()

    @property
    def links(self) -> list[tuple[str, str]]:
        """(src, dst) of every link table."""
        out = []
        for p in self._dir.table_paths():
            src, sep, dst = p.name.removesuffix(".parquet").partition("__")
            if p.parent.name == "links" and sep:
                out.append((src, dst))
        return sorted(out)

    # -- tables ----------------------------------------------------------------------------
    def _get(self, key: str, path: Path) -> pa.Table:
        if self._closed:
            raise ValueError(f"{self.path}: run is closed")
        if key not in self._cache:
            self._cache[key] = read_arrow(path)
        return self._cache[key]

    def telemetry(self, car: str) -> pa.Table:
        """``cars/<car>.parquet``: one row per control tick (columns: docs/architecture.md)."""
        return self._get(f"cars/{car}", self._dir.car_path(car))

    def link(self, src: str, dst: str) -> pa.Table:
        """``links/<src>__<dst>.parquet``: the per-sample ground truth of the link."""
        return self._get(f"links/{src}__{dst}", self._dir.link_path(src, dst))

    def timing(self, car: str) -> pa.Table:
        """``timing/<car>.parquet``: loop timing (distributed runs only)."""
        return self._get(f"timing/{car}", self._dir.timing_path(car))

    @property
    def tables(self) -> dict[str, pa.Table]:
        """Every table, keyed ``cars/<id>``, ``links/<src>__<dst>``, ``timing/<id>``."""
        out: dict[str, pa.Table] = {}
        for p in self._dir.table_paths():
            key = f"{p.parent.name}/{p.name.removesuffix('.parquet')}"
            out[key] = self._get(key, p)
        return out

    def summary(self) -> pa.Table:
        """One row per car: role, follows, and the main errors of ``metrics.json`` (m)."""
        fields = ("rms_error_m", "max_error_m", "rms_error_last10s_m", "global_rms_error_m")
        m = self.metrics
        rows = [{"car": cid, "role": c.role, "follows": c.follows,
                 **{f: getattr(c, f) for f in fields}}
                for cid, c in (m.cars.items() if m is not None else ())]
        return pa.Table.from_pylist(rows)

    # -- lifecycle -------------------------------------------------------------------------
    def load(self) -> Run:
        """Read every table now; returns self."""
        self.tables  # noqa: B018 - reading is the point
        return self

    def close(self) -> None:
        """Drop the cached tables (idempotent)."""
        self._cache.clear()
        self._closed = True

    def __repr__(self) -> str:
        name = (self.scenario.get("scenario") or {}).get("name", "?")
        note: str | None = None
        try:
            m = self.metrics
        except ValueError as exc:  # another schema version: say so, show the tables
            m, note = None, f"  metrics.json unreadable: {exc}"
        mode = m.run.mode if m is not None else "?"
        lines = [f"<formation.Run {str(self.path)!r}: scenario {name}, {mode}"
                 + (f", {m.end_s:.1f} s" if m is not None else "") + ">"]
        for cid, c in (m.cars.items() if m is not None else ()):
            rms_s = f"{c.rms_error_m * 1e3:.3g} mm" if c.rms_error_m is not None else "-"
            lines.append(f"  car {cid:<6} {c.role:<8} rms error {rms_s}")
        for lk, k in (m.links.items() if m is not None else ()):
            lines.append(f"  link {lk:<10} lost {k.lost} of {k.samples}")
        if note is not None:
            lines.append(note)
        lines.append(f"  tables: {', '.join(self._table_keys())}")
        return "\n".join(lines)

    def _table_keys(self) -> Iterator[str]:
        for p in self._dir.table_paths():
            yield f"{p.parent.name}/{p.name.removesuffix('.parquet')}"


def open_run(path: str | Path, /) -> Run:
    """Open a run directory lazily (tables are read when first asked for)."""
    return Run(path)


def load_run(path: str | Path, /) -> Run:
    """Open a run directory and read every table at once."""
    return Run(path).load()


@dataclass(frozen=True)
class SweepResult:
    """An opened sweep directory: its spec, its results table, its runs."""

    path: Path
    spec: dict[str, Any]
    results: pa.Table

    def run(self, job: str, /) -> Run:
        """The run directory of one job (``results["job"]``), opened."""
        return open_run(self.path / "runs" / job)

    def __repr__(self) -> str:
        sets = ", ".join(f"{p} ({len(v)} values)" for p, v in self.spec.get("sets", []))
        return (f"<formation.SweepResult {str(self.path)!r}: {self.results.num_rows} runs, "
                f"{self.spec.get('seeds')} seed(s), clock {self.spec.get('clock')}; {sets}>")


def open_sweep(path: str | Path, /) -> SweepResult:
    """A sweep directory written by ``formation sweep`` (its ``results.parquet``)."""

    p = Path(path)
    return SweepResult(p, dict(load_spec(p)), read_results(p))
