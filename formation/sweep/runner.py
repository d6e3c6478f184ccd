"""``formation sweep``: a parameter study over a scenario file, one ordinary run per job.

    formation sweep SCENARIO --set PATH=V1,V2,... [--set ...] [--seeds N] [--jobs J]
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
                                    "sweep": {job, overrides, seed}; job.json: exit code, wall time
    DIR/logs/<job>.log              the output of the job's ``formation run``
    DIR/results.parquet, .csv       one row per finished job (RESULT_* below)
    DIR/figures/                    formation/sweep/plots.py

Jobs run as separate ``formation run`` processes: one-process (``--inprocess``) and virtual-clock
runs ``--jobs`` at a time, real-time runs one at a time (they share the machine's cores with
their timing). A second identical call skips the jobs whose ``job.json`` says exit code 0 and
reruns the others; a call that differs in anything but ``--jobs`` is refused (exit 2).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from formation.rundir.directory import RESOLVED_FILE, read_json, write_json
from formation.scenario.overrides import apply_overrides, read_toml
from formation.scenario.toml_out import dumps_toml
from formation.sweep.plots import plot_sweep
from formation.sweep.results import collect, write_results
from formation.sweep.spec import PARALLEL_CLOCKS, Job, Sweep


# ------------------------------------------------------------------------------ running
def run_command(sweep: Sweep, job: Job, out: Path) -> list[str]:
    """The ``formation run`` command line of a job."""
    cmd = [sys.executable, "-m", "formation", "run", str(out / "jobs" / f"{job.name}.toml"),
           "--out", str(out / "runs" / job.name), "--quiet"]
    if sweep.clock == "inprocess":
        cmd.append("--inprocess")
    else:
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
    table = collect(sweep, out)
    write_results(table, out)
    figures = plot_sweep(out)
    failed = sorted(n for n, rc in codes.items() if rc != 0)
    return {"jobs": len(sweep.jobs), "ran": len(todo), "failed": failed, "figures": figures}


