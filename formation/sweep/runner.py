"""``formation sweep``: a parameter study over a scenario file, one ordinary run per job.

    formation sweep SCENARIO --set PATH=V1,V2,... [--set ...] [--seeds N]
                    [--jobs J | --scheduler ADDRESS [--scheduler-timeout S]]
                    [--inprocess | --clock virtual | --clock real] [--duration S] --out DIR
    formation sweep --plot DIR

The grid is the cartesian product of the ``--set`` values (paths:
``formation/scenario/overrides.py``) times ``N`` seeds: repetition r sets ``scenario.seed`` to the
file's seed + r, so every parameter point sees the same random streams (OMNeT++'s ``seed-set =
${repetition}``). As in a Hydra multirun, every job is resolved and validated before the first one
starts (a bad path or value is named, exit 2), jobs are numbered 0..n-1 and printed as they start,
and each job directory holds its resolved scenario with its overrides. Layout::

    DIR/sweep.json                  the sweep: scenario, --set values, seeds, clock, every job
    DIR/jobs/<job>.toml             each job's scenario file (the original with its overrides)
    DIR/runs/<job>/                 an ordinary run directory; scenario.resolved.json gets
                                    "sweep": {job, overrides, seed}; job.json: exit code, wall
                                    time, command, executor (formation/sweep/jobs.py)
    DIR/logs/<job>.log              the output of the job's ``formation run``
    DIR/results.parquet, .csv       one row per job (formation/sweep/results.py)
    DIR/figures/                    formation/sweep/plots.py

Jobs run as separate ``formation run`` processes (``formation/sweep/jobs.py``), with the
``FORMATION_*`` settings of this process. Two executors run them:

- local (default): one-process (``--inprocess``) and virtual-clock runs ``--jobs`` at a time,
  real-time runs one at a time (they share the machine's cores with their timing);
- Dask (``--scheduler ADDRESS``): one-process and virtual-clock runs on an existing
  ``dask.distributed`` cluster, each run directory sent back here
  (``formation/sweep/cluster.py``); real-time runs never (``--clock real`` is refused).

Both write the same ``DIR``, so the results table is the same, bit for bit. A second identical
call skips the jobs whose ``job.json`` says exit code 0 and reruns the others, with either
executor; a call that differs in anything but ``--jobs`` and the executor is refused (exit 2).
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from formation.rundir.directory import read_json, write_json
from formation.scenario.overrides import apply_overrides, read_toml
from formation.scenario.toml_out import dumps_toml
from formation.settings import Settings, load_settings
from formation.sweep import SCHEDULER_TIMEOUT_S
from formation.sweep.jobs import guarded, job_done, local_command, record_job, sweep_job_file
from formation.sweep.plots import plot_sweep
from formation.sweep.results import collect, write_results
from formation.sweep.spec import PARALLEL_CLOCKS, Job, Sweep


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
        sweep_job_file(out, job).write_text(text, encoding="utf-8")
    write_json(spec_path, spec)


class _Runner:
    """The local executor: starts the jobs' processes and ends them (by PID) on an interrupt."""

    def __init__(self, sweep: Sweep, out: Path, env: Mapping[str, str],
                 say: Callable[[str], None]) -> None:
        self.sweep, self.out, self.say = sweep, out, say
        self.env = dict(env)
        self.stopping = threading.Event()
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.lock = threading.Lock()

    def run_job(self, job: Job) -> int:
        if self.stopping.is_set():
            return 130
        cmd = local_command(self.sweep, job, self.out)
        shutil.rmtree(self.out / "runs" / job.name, ignore_errors=True)  # an unfinished try
        vals = " ".join(f"{k}={v!r}" for k, v in job.values.items())
        self.say(f"[sweep] #{job.index} {job.name}: {vals} seed={job.seed}")
        t0, started = time.monotonic(), time.time()
        with open(self.out / "logs" / f"{job.name}.log", "wb") as log:
            proc = subprocess.Popen(guarded(cmd), stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=self.env)
            with self.lock:
                self.procs[job.name] = proc
            try:
                rc = proc.wait()
            finally:
                with self.lock:
                    self.procs.pop(job.name, None)
        wall = time.monotonic() - t0
        record_job(self.out, job, rc, started, wall, cmd, executor="local")
        status = "ok" if rc == 0 else f"exit {rc} (see logs/{job.name}.log)"
        self.say(f"[sweep] #{job.index} {job.name} done in {wall:.1f} s: {status}")
        return rc

    def run_all(self, todo: list[Job], parallel: int) -> dict[str, int]:
        codes: dict[str, int] = {}
        try:
            with ThreadPoolExecutor(max_workers=parallel) as pool:
                for job, rc in zip(todo, pool.map(self.run_job, todo), strict=True):
                    codes[job.name] = rc
        except BaseException:
            self.stop_all()
            raise
        return codes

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


def _connect(sweep: Sweep, scheduler: str, timeout_s: float) -> Any:
    """A Dask client of `scheduler` (ValueError: the clock, dask missing, no scheduler)."""
    if sweep.clock not in PARALLEL_CLOCKS:
        raise ValueError("--scheduler: real-time sweeps run here, one job at a time (their "
                         "timing is the point); use --inprocess or --clock virtual on a cluster")
    try:
        # lazy: dask.distributed (the `cluster` extra) only for a sweep on a cluster
        from formation.sweep.cluster import connect, quiet_dask_logs
    except ImportError as exc:
        raise ValueError(f"--scheduler needs dask.distributed ({exc}): install it with "
                         f"pip install 'formation[cluster]'") from None
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        quiet_dask_logs()
    return connect(scheduler, timeout_s)


def run_sweep(sweep: Sweep, out: str | Path, jobs: int = 1, quiet: bool = False,
              scheduler: str | None = None, scheduler_timeout_s: float = SCHEDULER_TIMEOUT_S,
              settings: Settings | None = None) -> dict[str, Any]:
    """Run every unfinished job, then write the results and figures; a summary dict.

    ``jobs``: jobs at a time on this machine; ``scheduler``: run them on the Dask cluster of
    that scheduler instead (connected to, or ValueError, within ``scheduler_timeout_s`` s,
    before ``out`` is touched); ``settings``: the ``FORMATION_*`` settings every job runs with,
    here or on a worker (default: this process's environment).
    """
    out = Path(out)
    settings = load_settings() if settings is None else settings

    def say(text: str) -> None:
        if not quiet:
            print(text, flush=True)

    client = _connect(sweep, scheduler, scheduler_timeout_s) if scheduler is not None else None
    try:
        _prepare(sweep, out)
        todo = [j for j in sweep.jobs if not job_done(out, j)]
        done = len(sweep.jobs) - len(todo)
        if client is not None:
            from formation.sweep.cluster import run_on_cluster  # lazy: dask, as above

            say(f"[sweep] {len(sweep.jobs)} job(s), {done} already done, on the cluster, "
                f"clock {sweep.clock}")
            codes = run_on_cluster(client, sweep, out, todo, settings.to_environ(), say)
        else:
            parallel = max(1, int(jobs)) if sweep.clock in PARALLEL_CLOCKS else 1
            if sweep.clock not in PARALLEL_CLOCKS and jobs > 1:
                say("[sweep] real-time runs go one at a time (--jobs ignored)")
            say(f"[sweep] {len(sweep.jobs)} job(s), {done} already done, {parallel} at a time, "
                f"clock {sweep.clock}")
            codes = _Runner(sweep, out, settings.child_environ(), say).run_all(todo, parallel)
    finally:
        if client is not None:
            client.close()
    table = collect(sweep, out)
    write_results(table, out)
    figures = plot_sweep(out)
    failed = sorted(n for n, rc in codes.items() if rc != 0)
    return {"jobs": len(sweep.jobs), "ran": len(todo), "failed": failed, "figures": figures}

