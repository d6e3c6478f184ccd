"""``formation soak``: a long real-time run, watched from outside while it goes on.

The soak starts ``formation run SCENARIO --duration 60 M --quiet`` (the launcher, unchanged, as
its own process) and every ``every_s`` seconds samples each process that the launcher names in
``<run>/log/processes.json`` (the launcher, which hosts the embedded Zenoh router, the recorder
and every car) and the tables the recorder has written so far (their part files). One row per
process per sample goes to ``<run>/soak/samples.csv`` as soon as it is taken (`SoakSample`
defines the columns, docs/run-directory.md documents them), and at the end the samples are
plotted to ``<run>/soak/soak.png`` and summed up on stdout. When the run has ended, a last
row per car holds the counts of ``metrics.json`` (the finished tables).

What a car's row holds, from the part files that arrived since the previous sample:

- pose latency (``t_receive_s - t_source_s`` of the samples delivered on the link into the car,
  `formation.analysis.metrics`), p50, p99, p99.99 and max over the interval;
- late ticks and ticks since the start (``lateness_s`` of a whole control period or more, plus
  ticks a frozen loop skipped: `formation.analysis.realtime`);
- lost samples since the start on the link into the car (dropped, or a sequence number never
  seen between the first and the last);
- missing telemetry chunks: the chunk numbers of the car's tables between the lowest and the
  highest that have arrived that have not arrived (a resend may still fill them; the run's
  final count is ``metrics.json``'s ``missing_chunks``, printed at the end).

Disk. Before anything starts, `disk_needed` bounds the bytes the run directory can reach (three
times the raw float64 bytes of every table: the part files, a table's merged copy beside them,
the telemetry rewritten with its error columns; and every recorded MCAP message at its largest
size); the soak says it and refuses (exit 2) when the file system has less free. The largest
run-directory size it saw is printed beside the bound at the end.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from pydantic import BaseModel, ConfigDict, Field

from agents.car import TELEMETRY_COLUMNS
from formation.analysis.error_series import ERROR_COLUMNS
from formation.analysis.metrics_file import MetricsFileError, read_metrics
from formation.analysis.metrics_model import DistributedRun
from formation.rundir.directory import (
    ORDER_COLUMN,
    TIMING_COLUMNS,
    RunDirectory,
    part_files,
    read_json,
)
from formation.rundir.recording import RECORD_RATE_HZ, REFERENCE_MAX_POINTS, SCENE_RATE_HZ
from formation.scenario.budget import duration_problem
from formation.scenario.document import Scenario
from linklog import LINK_COLUMNS

SOAK_DIR = "soak"
SAMPLES_FILE = "samples.csv"
PLOT_FILE = "soak.png"
DEFAULT_EVERY_S = 10.0
MCAP_MESSAGE_MAX_BYTES = 1024  # every recorded message but the reference path is smaller
MCAP_CAR_TOPICS = 4  # pose, measured pose, errors, inputs: each at RECORD_RATE_HZ
FIXED_ALLOWANCE_BYTES = 64 * 1024 * 1024  # figures, logs, metrics, scenario files
TABLE_COPIES = 3  # part files, a merged copy beside them, the rewritten telemetry


class SoakSample(BaseModel):
    """One row of ``soak/samples.csv``: one process at one sample. Car-only fields are empty
    (NaN) for the launcher and the recorder."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    t_s: float = Field(description="wall time since the soak started the run, s")
    process: str = Field(description="launcher (hosts the embedded router), recorder, car-<id>")
    pid: int = Field(description="the process's PID; -1 once it has ended")
    rss_mb: float = Field(description="resident memory (VmRSS), MB (2^20 bytes)")
    fds: float = Field(description="open file descriptors")
    threads: float = Field(description="threads")
    run_dir_bytes: float = Field(description="bytes of every file of the run directory "
                                             "(soak/ excluded), the same in every row of a sample")
    latency_p50_s: float = Field(math.nan, description="pose latency into the car, median "
                                                       "over the interval, s")
    latency_p99_s: float = Field(math.nan, description="pose latency, 99th percentile, s")
    latency_p9999_s: float = Field(math.nan, description="pose latency, 99.99th percentile, s")
    latency_max_s: float = Field(math.nan, description="pose latency, largest in the interval, s")
    latency_samples: float = Field(math.nan, description="delivered samples in the interval")
    ticks: float = Field(math.nan, description="control ticks recorded since the start")
    late_ticks: float = Field(math.nan, description="late ticks since the start")
    lost_samples: float = Field(math.nan, description="pose samples lost on the link into the "
                                                      "car since the start")
    missing_chunks: float = Field(math.nan, description="telemetry chunks of the car not "
                                                        "arrived between the lowest and the "
                                                        "highest arrived")


SAMPLE_COLUMNS: tuple[str, ...] = tuple(SoakSample.model_fields)


# ------------------------------------------------------------------------------ disk
def disk_needed(scenario: Scenario, duration_s: float) -> int:
    """An upper bound of the bytes the run directory of ``scenario`` run for ``duration_s``
    reaches at any moment (the module docstring)."""
    sim = scenario.to_sim_config()
    cars = len(scenario.car_ids)
    links = sum(1 for c in scenario.cars if c.follows is not None)
    tick_hz, pose_hz = sim.timing.control_rate_hz, sim.timing.publish_rate_hz
    row_bytes_per_s = 8.0 * (cars * tick_hz * (len(TELEMETRY_COLUMNS) + len(ERROR_COLUMNS) + 1)
                             + cars * tick_hz * (len(TIMING_COLUMNS) + 1)
                             + links * pose_hz * (len(LINK_COLUMNS) + 1))  # +1: chunk number
    mcap_per_s = MCAP_MESSAGE_MAX_BYTES * (cars * (MCAP_CAR_TOPICS * RECORD_RATE_HZ)
                                           + SCENE_RATE_HZ + links * pose_hz)
    reference = 64 * REFERENCE_MAX_POINTS  # three float64 per point and their framing
    return int(TABLE_COPIES * row_bytes_per_s * duration_s + mcap_per_s * duration_s
               + reference + FIXED_ALLOWANCE_BYTES)


def dir_bytes(path: Path, skip: Sequence[str] = (SOAK_DIR,)) -> int:
    """Bytes of every file under ``path``, top-level entries named in ``skip`` left out (files
    that vanish while being counted count 0)."""
    total = 0
    for entry in path.iterdir() if path.is_dir() else ():
        if entry.name in skip:
            continue
        for f in (entry.rglob("*") if entry.is_dir() else (entry,)):
            try:
                if f.is_file():
                    total += f.stat().st_size
            except OSError:
                pass
    return total


# ------------------------------------------------------------------------------ processes
@dataclass(frozen=True)
class ProcStat:
    """What /proc says of one process."""

    rss_mb: float
    fds: float
    threads: float


def proc_stat(pid: int) -> ProcStat | None:
    """Resident memory, open descriptors and threads of ``pid``; None when it has ended."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    if fields.get("State", "").strip().startswith("Z"):
        return None
    rss_kb = float(fields.get("VmRSS", "0 kB").split()[0])
    return ProcStat(rss_kb / 1024.0, float(fds), float(fields.get("Threads", "0").strip()))


# ------------------------------------------------------------------------------ tables
@dataclass
class TableTail:
    """The rows of a table being recorded that arrived since the last call of `new_rows`,
    read from its part files (`formation.rundir.directory.part_files`): a row group is read
    only when it holds a chunk number not seen yet."""

    path: Path
    seen: set[int] = field(default_factory=set)

    def _row_groups(self) -> Iterator[tuple[pq.ParquetFile, int]]:
        for f in part_files(self.path):
            try:
                pf = pq.ParquetFile(f)
            except OSError:
                continue  # merged and removed meanwhile: its rows are in the merged part
            j = pf.schema_arrow.names.index(ORDER_COLUMN)
            for g in range(pf.metadata.num_row_groups):
                stats = pf.metadata.row_group(g).column(j).statistics
                if stats is not None and stats.has_min_max and all(
                        k in self.seen for k in range(int(stats.min), int(stats.max) + 1)):
                    continue
                yield pf, g

    def new_rows(self) -> dict[str, np.ndarray]:
        """Columns of the rows whose chunks were not seen before (empty dict: none)."""
        got: list[dict[str, np.ndarray]] = []
        before = np.fromiter(self.seen, dtype=np.float64, count=len(self.seen))
        arrived: set[int] = set()  # a chunk may span two row groups: marked seen at the end
        for pf, g in self._row_groups():
            try:
                t = pf.read_row_group(g)
            except OSError:
                continue
            chunk = t[ORDER_COLUMN].to_numpy()
            keep = ~np.isin(chunk, before)
            if not keep.any():
                continue
            got.append({c: t[c].to_numpy()[keep] for c in t.column_names})
            arrived.update(int(k) for k in np.unique(chunk[keep]))
        self.seen |= arrived
        if not got:
            return {}
        return {c: np.concatenate([g[c] for g in got]) for c in got[0]}

    def missing(self) -> int:
        """Chunk numbers between the lowest and the highest seen that were not seen (a chunk
        without rows leaves none in the table: one before the first row is not counted)."""
        return max(self.seen) - min(self.seen) + 1 - len(self.seen) if self.seen else 0


@dataclass
class CarWatch:
    """The running figures of one car, fed by its tables' new rows."""

    car: str
    rate_hz: float
    timing: TableTail
    telemetry: TableTail
    link: TableTail | None
    ticks: int = 0
    late: int = 0
    link_seq_min: float = math.inf
    link_seq_max: float = -math.inf
    link_first: int = 0
    link_dropped: int = 0

    def sample(self) -> dict[str, float]:
        """This interval's latency and the counts since the start (`SoakSample`'s car fields)."""
        out: dict[str, float] = {}
        tim = self.timing.new_rows()
        if tim:
            skipped = int(np.nansum(tim["skipped"]))
            self.ticks += int(tim["lateness_s"].size) + skipped
            self.late += int(np.count_nonzero(tim["lateness_s"] >= 1.0 / self.rate_hz)) + skipped
        self.telemetry.new_rows()  # only its chunk numbers count (missing_chunks)
        out.update(ticks=self.ticks, late_ticks=self.late)
        if self.link is not None:
            rows = self.link.new_rows()
            lat = np.zeros(0)
            if rows:
                first = rows["duplicate"] == 0
                seq = rows["seq"][first]
                if seq.size:
                    self.link_seq_min = min(self.link_seq_min, float(seq.min()))
                    self.link_seq_max = max(self.link_seq_max, float(seq.max()))
                self.link_first += int(first.sum())
                self.link_dropped += int(np.count_nonzero(first & (rows["dropped"] != 0)))
                ok = (rows["dropped"] == 0) & np.isfinite(rows["t_receive_s"])
                lat = (rows["t_receive_s"] - rows["t_source_s"])[ok]
            gaps = (self.link_seq_max - self.link_seq_min + 1 - self.link_first
                    if self.link_first else 0)
            out["lost_samples"] = float(gaps + self.link_dropped)
            out["latency_samples"] = float(lat.size)
            if lat.size:
                p50, p99, p9999 = np.percentile(lat, [50, 99, 99.99])
                out.update(latency_p50_s=float(p50), latency_p99_s=float(p99),
                           latency_p9999_s=float(p9999), latency_max_s=float(lat.max()))
        tails = [self.timing, self.telemetry] + ([self.link] if self.link else [])
        out["missing_chunks"] = float(sum(t.missing() for t in tails))
        return out


def car_watches(scenario: Scenario, run: RunDirectory) -> dict[str, CarWatch]:
    """A `CarWatch` per car of the scenario, on the tables of ``run``."""
    rate = scenario.to_sim_config().timing.control_rate_hz
    out = {}
    for c in scenario.cars:
        link = (TableTail(run.link_path(c.follows, c.id)) if c.follows is not None else None)
        out[c.id] = CarWatch(c.id, rate, TableTail(run.timing_path(c.id)),
                             TableTail(run.car_path(c.id)), link)
    return out


# ------------------------------------------------------------------------------ the soak
@dataclass
class SoakResult:
    """What a soak ends with: the run's exit code, where its samples went, the disk bound and
    the largest size of the run directory seen, and metrics.json's missing chunks."""

    exit_code: int
    run_dir: Path
    samples: Path
    plot: Path | None
    disk_bound_bytes: int
    run_dir_bytes_max: int
    missing_chunks: dict[str, dict[str, int]] | None


class Soak:
    """One soak run (the module docstring). ``out``: the run directory; ``minutes``: the run's
    length; ``every_s``: the sampling period, s."""

    def __init__(self, scenario: Scenario, scenario_path: Path, out: Path, minutes: float,
                 every_s: float = DEFAULT_EVERY_S, say: bool = True) -> None:
        if not minutes > 0 or not math.isfinite(minutes):
            raise ValueError(f"--minutes must be a positive number, got {minutes}")
        if not every_s > 0 or not math.isfinite(every_s):
            raise ValueError(f"--every must be a positive number of seconds, got {every_s}")
        self.scenario, self.scenario_path, self.out = scenario, scenario_path, out
        self.duration_s = 60.0 * minutes
        why = duration_problem(len(scenario.cars), self.duration_s,
                               scenario.scenario.control_rate_hz, "--minutes")
        if why:
            raise ValueError(why)
        self.every_s = every_s
        self.say = say
        self.need = disk_needed(scenario, self.duration_s)

    def check_disk(self) -> str | None:
        """None when the file system of the run directory has the bytes `disk_needed` bounds;
        else why not."""
        probe = self.out
        while not probe.exists():
            probe = probe.parent
        free = shutil.disk_usage(probe).free
        if free < self.need:
            return (f"the run directory may need {self.need / 1e9:.2f} GB and {probe} has "
                    f"{free / 1e9:.2f} GB free")
        return None

    def _print(self, text: str) -> None:
        if self.say:
            print(text, flush=True)

    def run(self) -> SoakResult:
        """Run and sample until the launcher exits; write, plot and sum up the samples."""
        run = RunDirectory(self.out)
        soak_dir = run.path / SOAK_DIR
        soak_dir.mkdir(parents=True, exist_ok=True)
        samples = soak_dir / SAMPLES_FILE
        cmd = [sys.executable, "-m", "formation", "run", str(self.scenario_path), "--out",
               str(run.path), "--duration", repr(self.duration_s), "--quiet"]
        watches = car_watches(self.scenario, run)
        largest = 0
        with open(samples, "w", newline="") as fh, \
                open(soak_dir / "launcher.out", "wb") as launcher_out:
            writer = csv.DictWriter(fh, fieldnames=SAMPLE_COLUMNS)
            writer.writeheader()
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=launcher_out,
                                    stderr=subprocess.STDOUT)
            t0 = time.monotonic()
            try:
                next_at = t0 + self.every_s
                while proc.poll() is None:
                    time.sleep(max(0.0, min(0.2, next_at - time.monotonic())))
                    if time.monotonic() < next_at:
                        continue
                    next_at += self.every_s
                    rows = self._sample(run, watches, time.monotonic() - t0)
                    for r in rows:
                        writer.writerow(r.model_dump())
                    fh.flush()
                    largest = max([largest, *(int(r.run_dir_bytes) for r in rows)])
                code = proc.wait()
                size = dir_bytes(run.path)
                largest = max(largest, size)
                last, missing = final_rows(self.scenario, run, time.monotonic() - t0, size)
                for r in last:
                    writer.writerow(r.model_dump())
            except BaseException:
                if proc.poll() is None:  # our child: end it, it ends its own children
                    proc.terminate()
                    try:
                        proc.wait(timeout=120)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                raise
        plot = plot_samples(samples, soak_dir / PLOT_FILE)
        self._print((soak_dir / "launcher.out").read_text(errors="replace").rstrip())
        self._print(f"soak: {samples} ({PLOT_FILE} beside it); the run directory reached "
                    f"{largest / 1e6:.1f} MB of the {self.need / 1e6:.1f} MB bound; "
                    f"metrics.json: missing chunks {missing}")
        return SoakResult(int(code), run.path, samples, plot, self.need, largest, missing)

    def _sample(self, run: RunDirectory, watches: dict[str, CarWatch], t_s: float
                ) -> list[SoakSample]:
        pids = read_pids(run.log_dir / "processes.json")
        size = float(dir_bytes(run.path))
        rows = []
        for name, pid in pids.items():
            st = proc_stat(pid)
            car = watches.get(name.removeprefix("car-")) if name.startswith("car-") else None
            extra = car.sample() if car is not None else {}
            nan = math.nan
            rows.append(SoakSample(
                t_s=t_s, process=name, pid=pid if st else -1,
                rss_mb=st.rss_mb if st else nan, fds=st.fds if st else nan,
                threads=st.threads if st else nan, run_dir_bytes=size, **extra))
        return rows


def final_rows(scenario: Scenario, run: RunDirectory, t_s: float, size: int
               ) -> tuple[list[SoakSample], dict[str, dict[str, int]] | None]:
    """The last sample of every car, from ``metrics.json`` (the finished tables: what arrived
    after the last part files were merged counts too), and its missing chunks per car and
    table; nothing and None without it."""
    try:
        metrics = read_metrics(run)
    except MetricsFileError:
        return [], None
    if metrics is None or not isinstance(metrics.run, DistributedRun):
        return [], None
    missing = {c: dict(g) for c, g in metrics.run.missing_chunks.items()}
    rows = []
    for c in scenario.cars:
        rt = metrics.realtime.cars.get(c.id) if metrics.realtime is not None else None
        link = metrics.links.get(f"{c.follows}->{c.id}") if c.follows is not None else None
        rows.append(SoakSample(
            t_s=t_s, process=f"car-{c.id}", pid=-1, rss_mb=math.nan, fds=math.nan,
            threads=math.nan, run_dir_bytes=float(size),
            ticks=float(rt.ticks) if rt is not None else math.nan,
            late_ticks=float(rt.late_ticks) if rt is not None else math.nan,
            lost_samples=float(link.lost) if link is not None else math.nan,
            missing_chunks=float(sum(missing.get(c.id, {}).values()))))
    return rows, missing


def read_pids(path: Path) -> dict[str, int]:
    """``processes.json`` (name -> PID), {} while it is absent or half written."""
    try:
        data = read_json(path)
    except (OSError, ValueError):
        return {}
    return {str(k): int(v) for k, v in data.items()} if isinstance(data, dict) else {}


def read_samples(path: str | Path) -> dict[str, list[SoakSample]]:
    """``soak/samples.csv`` into its model, per process in time order; ValueError naming the
    file and row when a row does not fit."""
    out: dict[str, list[SoakSample]] = {}
    with open(path, newline="") as fh:
        for i, row in enumerate(csv.DictReader(fh), start=2):
            try:
                s = SoakSample.model_validate({k: (v if v != "" else math.nan)
                                               for k, v in row.items()})
            except ValueError as exc:
                raise ValueError(f"{path}: row {i} does not fit SoakSample: {exc}") from exc
            out.setdefault(s.process, []).append(s)
    return out


def plot_samples(samples: Path, dest: Path) -> Path | None:
    """The samples over time, one panel per figure (memory, descriptors, threads, run
    directory, latency, late ticks, lost and missing); None when there is no sample."""
    data = read_samples(samples)
    if not data:
        return None
    # lazy: matplotlib only when a soak is plotted
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 2, figsize=(12, 12), sharex=True)
    panels = [("rss_mb", "resident memory, MB"), ("fds", "open file descriptors"),
              ("threads", "threads"), ("run_dir_bytes", "run directory, MB"),
              ("latency_p50_s", "pose latency, ms"), ("late_ticks", "late ticks"),
              ("lost_samples", "lost samples"), ("missing_chunks", "missing chunks")]
    for ax, (col, label) in zip(axes.flat, panels, strict=True):
        for name, rows in data.items():
            t = np.array([r.t_s for r in rows]) / 60.0
            if col == "run_dir_bytes":
                if name == "launcher":
                    ax.plot(t, np.array([r.run_dir_bytes for r in rows]) / 1e6, label="run")
                continue
            if col == "latency_p50_s":
                for q, style in (("p50", "-"), ("p99", "--"), ("p9999", ":"), ("max", "-.")):
                    v = np.array([getattr(r, f"latency_{q}_s") for r in rows]) * 1e3
                    if np.isfinite(v).any():
                        ax.plot(t, v, style, label=f"{name} {q}")
                continue
            v = np.array([getattr(r, col) for r in rows])
            if np.isfinite(v).any():
                ax.plot(t, v, label=name)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time, min")
    fig.tight_layout()
    fig.savefig(dest, dpi=100)
    plt.close(fig)
    return dest


__all__ = ["SAMPLE_COLUMNS", "Soak", "SoakResult", "SoakSample", "disk_needed", "read_samples"]
