"""``formation sweep``: a parameter study over a scenario file, one ordinary run per job.

    formation sweep SCENARIO --set PATH=V1,V2,... [--set ...] [--seeds N] [--jobs J]
                    [--inprocess | --clock virtual | --clock real] [--duration S] --out DIR
    formation sweep --plot DIR

The grid is the cartesian product of the ``--set`` values (paths: ``formation/overrides.py``)
times ``N`` seeds: repetition r sets ``scenario.seed`` to the file's seed + r, so every parameter
point sees the same random streams (OMNeT++'s ``seed-set = ${repetition}``). As in a Hydra
multirun, every job is resolved and validated before the first one starts (a bad path or value is
named, exit 2), jobs are numbered 0..n-1 and printed as they start, and each job directory holds
its resolved scenario with its overrides. Layout::

    DIR/sweep.json                  the sweep: scenario, --set values, seeds, clock, every job
    DIR/jobs/<job>.toml             each job's scenario file (the original with its overrides)
    DIR/runs/<job>/                 an ordinary run directory; scenario.resolved.json gets
                                    "sweep": {job, overrides, seed}; job.json: exit code, wall time
    DIR/logs/<job>.log              the output of the job's ``formation run``
    DIR/results.parquet, .csv       one row per finished job (RESULT_* below)
    DIR/figures/                    formation/sweep_plots.py

Jobs run as separate ``formation run`` processes: one-process (``--inprocess``) and virtual-clock
runs ``--jobs`` at a time, real-time runs one at a time (they share the machine's cores with
their timing). A second identical call skips the jobs whose ``job.json`` says exit code 0 and
reruns the others; a call that differs in anything but ``--jobs`` is refused (exit 2).
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import itertools
import json
import math
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.overrides import (
    OverrideError,
    apply_overrides,
    parse_set,
    read_toml,
    scenario_with,
)
from formation.rundir import RESOLVED_FILE, read_json, write_json
from formation.scenario import ScenarioError
from formation.toml_out import dumps_toml

SWEEP_VERSION = 1
CLOCKS = ("inprocess", "virtual", "real")
PARALLEL_CLOCKS = ("inprocess", "virtual")
RESULT_CAR_FIELDS = ("rms_error_m", "max_error_m", "rms_error_last10s_m", "max_error_blend_m",
                     "global_rms_error_m")
RESULT_REALTIME_FIELDS = ("late_fraction", "lag_p99_s", "lag_max_s")  # real-time sweeps only
RESULT_LINK_FIELDS = ("samples", "lost", "loss_ratio", "latency_p50_s", "latency_p99_s",
                      "stale_s")
EXIT_INVALID = 2


@dataclass(frozen=True)
class Job:
    """One run of the sweep: its number, name and overrides (``scenario.seed`` included)."""

    index: int
    name: str
    values: dict[str, Any]  # the swept paths' values
    seed: int

    @property
    def overrides(self) -> dict[str, Any]:
        return {**self.values, "scenario.seed": self.seed}


@dataclass(frozen=True)
class Sweep:
    """A resolved, validated sweep (see :func:`plan`)."""

    scenario: Path
    sets: list[tuple[str, list[Any]]]
    seeds: int
    clock: str
    duration_s: float | None
    jobs: list[Job]

    def spec(self) -> dict[str, Any]:
        """What identifies the sweep (``sweep.json``); ``--jobs`` is not part of it."""
        return {
            "version": SWEEP_VERSION,
            "scenario": str(self.scenario),
            "scenario_sha256": hashlib.sha256(self.scenario.read_bytes()).hexdigest(),
            "sets": [[p, v] for p, v in self.sets],
            "seeds": self.seeds,
            "clock": self.clock,
            "duration_s": self.duration_s,
            "jobs": [{"job": j.name, "values": j.values, "seed": j.seed} for j in self.jobs],
        }


def plan(
    scenario: str | Path,
    sets: Sequence[str],
    seeds: int = 1,
    clock: str = "inprocess",
    duration_s: float | None = None,
) -> Sweep:
    """Resolve and validate every job; ScenarioError or ValueError naming the first bad input."""
    path = Path(scenario).resolve()
    base = read_toml(path)
    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"--seeds must be an integer >= 1, got {seeds!r}")
    if clock not in CLOCKS:
        raise ValueError(f"--clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    if duration_s is not None and not (0 < duration_s < math.inf):
        raise ValueError(f"--duration must be finite and > 0, got {duration_s!r}")
    parsed: list[tuple[str, list[Any]]] = [parse_set(s) for s in sets]
    if not parsed:
        raise ValueError("nothing to sweep: give at least one --set PATH=V1,V2,...")
    paths = [p for p, _ in parsed]
    if len(set(paths)) != len(paths):
        twice = sorted({p for p in paths if paths.count(p) > 1})
        raise ValueError(f"a path is given twice: {twice}")
    if "scenario.seed" in paths and seeds > 1:
        raise ValueError("--set scenario.seed and --seeds > 1 both choose the seed: use one")
    section = base.get("scenario")
    seed0 = int(section.get("seed", 0)) if isinstance(section, dict) else 0
    points = list(itertools.product(*(v for _, v in parsed)))
    n = len(points) * seeds
    width = max(3, len(str(n - 1)))
    jobs: list[Job] = []
    for point in points:
        values = dict(zip(paths, point, strict=True))
        for r in range(seeds):
            seed = int(values.get("scenario.seed", seed0 + r))
            jobs.append(Job(len(jobs), f"{len(jobs):0{width}d}", values, seed))
    problems: list[str] = []
    checked: set[str] = set()
    for job in jobs:
        key = json.dumps(job.overrides, sort_keys=True, default=str)
        if key in checked:
            continue
        checked.add(key)
        try:
            scenario_with(path, job.overrides)
        except ScenarioError as exc:
            problems += [p for p in exc.problems if p not in problems]
        except (OverrideError, ValueError) as exc:
            if str(exc) not in problems:
                problems.append(str(exc))
    if problems:
        raise ScenarioError(str(scenario), problems)
    return Sweep(path, parsed, seeds, clock, duration_s, jobs)


# ------------------------------------------------------------------------------ running
@functools.cache
def _clock_supported() -> bool:
    """Whether ``formation run`` has a ``--clock`` option on this installation."""
    from formation.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return any("--clock" in a.option_strings for a in sub.choices["run"]._actions)


def run_command(sweep: Sweep, job: Job, out: Path) -> list[str]:
    """The ``formation run`` command line of a job."""
    cmd = [sys.executable, "-m", "formation.cli", "run", str(out / "jobs" / f"{job.name}.toml"),
           "--out", str(out / "runs" / job.name), "--quiet"]
    if sweep.clock == "inprocess":
        cmd.append("--inprocess")
    elif _clock_supported():  # else the only clock there is: real time
        cmd += ["--clock", sweep.clock]
    if sweep.duration_s is not None:
        cmd += ["--duration", repr(float(sweep.duration_s))]
    return cmd


def job_done(out: Path, job: Job) -> bool:
    """True if the job finished with exit code 0 in an earlier call."""
    p = out / "runs" / job.name / "job.json"
    try:
        return read_json(p).get("exit_code") == 0
    except (OSError, ValueError):
        return False


def _prepare(sweep: Sweep, out: Path) -> None:
    spec = sweep.spec()
    spec_path = out / "sweep.json"
    if spec_path.exists():
        old = read_json(spec_path)
        if old != json.loads(json.dumps(spec)):
            raise ValueError(f"{out} holds a different sweep (sweep.json differs): choose "
                             f"another --out, or repeat that sweep's exact arguments")
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("jobs", "runs", "logs"):
        (out / sub).mkdir(exist_ok=True)
    base = read_toml(sweep.scenario)
    for job in sweep.jobs:
        header = [f"formation sweep job {job.name}: {sweep.scenario} with"] + [
            f"  {k} = {v!r}" for k, v in job.overrides.items()]
        text = dumps_toml(apply_overrides(base, job.overrides), header)
        (out / "jobs" / f"{job.name}.toml").write_text(text, encoding="utf-8")
    write_json(spec_path, spec)


def _record_job(out: Path, job: Job, rc: int, started: float, wall_s: float,
                cmd: list[str]) -> None:
    run = out / "runs" / job.name
    if (run / RESOLVED_FILE).exists():
        resolved = read_json(run / RESOLVED_FILE)
        resolved["sweep"] = {"job": job.name, "overrides": job.overrides, "seed": job.seed}
        write_json(run / RESOLVED_FILE, resolved)
    if run.is_dir():
        write_json(run / "job.json", {"job": job.name, "values": job.values, "seed": job.seed,
                                      "exit_code": rc, "started_unix_s": started,
                                      "wall_s": wall_s, "command": cmd})


class _Runner:
    """Starts the jobs' processes and ends them (by PID) on an interrupt."""

    def __init__(self, sweep: Sweep, out: Path, quiet: bool) -> None:
        self.sweep, self.out, self.quiet = sweep, out, quiet
        self.stopping = threading.Event()
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.lock = threading.Lock()

    def say(self, text: str) -> None:
        if not self.quiet:
            print(text, flush=True)

    def run_job(self, job: Job) -> int:
        if self.stopping.is_set():
            return 130
        cmd = run_command(self.sweep, job, self.out)
        shutil.rmtree(self.out / "runs" / job.name, ignore_errors=True)  # an unfinished try
        vals = " ".join(f"{k}={v!r}" for k, v in job.values.items())
        self.say(f"[sweep] #{job.index} {job.name}: {vals} seed={job.seed}")
        t0, started = time.monotonic(), time.time()
        with open(self.out / "logs" / f"{job.name}.log", "wb") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL)
            with self.lock:
                self.procs[job.name] = proc
            try:
                rc = proc.wait()
            finally:
                with self.lock:
                    self.procs.pop(job.name, None)
        wall = time.monotonic() - t0
        _record_job(self.out, job, rc, started, wall, cmd)
        status = "ok" if rc == 0 else f"exit {rc} (see logs/{job.name}.log)"
        self.say(f"[sweep] #{job.index} {job.name} done in {wall:.1f} s: {status}")
        return rc

    def stop_all(self) -> None:
        """End every job process still running (SIGTERM, then SIGKILL after 10 s)."""
        self.stopping.set()
        with self.lock:
            procs = list(self.procs.values())
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def run_sweep(sweep: Sweep, out: str | Path, jobs: int = 1, quiet: bool = False) -> dict:
    """Run every unfinished job, then write the results and figures; a summary dict."""
    out = Path(out)
    _prepare(sweep, out)
    todo = [j for j in sweep.jobs if not job_done(out, j)]
    runner = _Runner(sweep, out, quiet)
    parallel = max(1, int(jobs)) if sweep.clock in PARALLEL_CLOCKS else 1
    if sweep.clock not in PARALLEL_CLOCKS and jobs > 1:
        runner.say("[sweep] real-time runs go one at a time (--jobs ignored)")
    runner.say(f"[sweep] {len(sweep.jobs)} job(s), {len(sweep.jobs) - len(todo)} already done, "
               f"{parallel} at a time, clock {sweep.clock}")
    codes: dict[str, int] = {}
    try:
        with ThreadPoolExecutor(max_workers=parallel) as pool:
            for job, rc in zip(todo, pool.map(runner.run_job, todo), strict=True):
                codes[job.name] = rc
    except BaseException:
        runner.stop_all()
        raise
    from formation.sweep_results import collect, write_results

    table = collect(sweep, out)
    write_results(table, out)
    from formation.sweep_plots import plot_sweep

    figures = plot_sweep(out)
    failed = sorted(n for n, rc in codes.items() if rc != 0)
    return {"jobs": len(sweep.jobs), "ran": len(todo), "failed": failed, "figures": figures}


def load_spec(out: str | Path) -> Mapping[str, Any]:
    """``DIR/sweep.json``; ValueError if ``out`` is not a sweep directory."""
    p = Path(out) / "sweep.json"
    if not p.is_file():
        raise ValueError(f"{out} is not a sweep directory (no sweep.json)")
    return read_json(p)
