"""One sweep job, the same under every executor: its command, its record, its run directory.

A job is one ``formation run`` of the job's scenario file (``DIR/jobs/<job>.toml``: the sweep's
scenario with the job's overrides) into a run directory, with the sweep's ``FORMATION_*``
settings, in one process (``--inprocess``) or on the virtual clock. The local executor
(``formation/sweep/runner.py``) runs it on this machine, the Dask executor
(``formation/sweep/cluster.py``) on a worker, which sends the run directory back; both record it
here, so ``DIR/runs/<job>/`` and its ``job.json`` are the same whichever ran it.

``job.json``: ``job``, ``values``, ``seed``, ``exit_code``, ``started_unix_s``, ``wall_s`` (the
``formation run`` process's wall time, s), ``command`` (its argv), ``executor`` (``local`` or
``dask``) and, for Dask, ``worker``, ``worker_host`` and ``worker_pid`` (the worker's address,
host name and process id).

A job's process is started under a guard (:func:`guarded`) that ends it with SIGTERM when the
process that started it dies (Linux ``PR_SET_PDEATHSIG``), so a sweep or a Dask worker killed
mid-job leaves no orphan run behind; ``formation run`` ends its own children on SIGTERM.
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Mapping
from pathlib import Path, PurePosixPath
from typing import Any

from formation.rundir.directory import RESOLVED_FILE, read_json, write_json
from formation.sweep.spec import Job, Sweep

JOB_FILE = "job.json"


class ClusterLost(RuntimeError):
    """The sweep lost its Dask scheduler part way (the message says how many jobs were kept)."""

# Run in the child before it becomes `formation run`: PR_SET_PDEATHSIG (1) = SIGTERM, then exit
# at once if the parent died before that (its pid is argv[1]), else exec the command.
_GUARD = ("import ctypes, os, signal, sys\n"
          "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)\n"
          "if os.getppid() != int(sys.argv[1]): sys.exit(143)\n"
          "os.execv(sys.argv[2], sys.argv[2:])\n")


def job_command(scenario_file: Path, run_dir: Path, clock: str,
                duration_s: float | None) -> list[str]:
    """The ``formation run`` argv of a job (``clock``: ``inprocess``, ``virtual`` or ``real``;
    ``duration_s``: the sweep's ``--duration``, s)."""
    cmd = [sys.executable, "-m", "formation", "run", str(scenario_file), "--out", str(run_dir),
           "--quiet"]
    cmd += ["--inprocess"] if clock == "inprocess" else ["--clock", clock]
    if duration_s is not None:
        cmd += ["--duration", repr(float(duration_s))]
    return cmd


def guarded(cmd: list[str]) -> list[str]:
    """``cmd`` run so that it gets SIGTERM when this process dies (Linux; elsewhere as is)."""
    if not sys.platform.startswith("linux"):
        return list(cmd)
    return [sys.executable, "-c", _GUARD, str(os.getpid()), *cmd]


def job_done(out: Path, job: Job) -> bool:
    """True if the job finished with exit code 0 in an earlier call."""
    try:
        return read_json(out / "runs" / job.name / JOB_FILE).get("exit_code") == 0
    except (OSError, ValueError, AttributeError):
        return False


def record_job(out: Path, job: Job, rc: int, started: float, wall_s: float, cmd: list[str],
               **extra: Any) -> None:
    """Add the job's overrides to its ``scenario.resolved.json`` and write its ``job.json``
    (nothing if the job left no run directory)."""
    run = out / "runs" / job.name
    if (run / RESOLVED_FILE).exists():
        resolved = read_json(run / RESOLVED_FILE)
        resolved["sweep"] = {"job": job.name, "overrides": job.overrides, "seed": job.seed}
        write_json(run / RESOLVED_FILE, resolved)
    if run.is_dir():
        write_json(run / JOB_FILE, {"job": job.name, "values": job.values, "seed": job.seed,
                                    "exit_code": rc, "started_unix_s": started,
                                    "wall_s": wall_s, "command": cmd, **extra})


def safe_relative(name: str) -> PurePosixPath:
    """`name` as a relative path inside a run directory; ValueError for an absolute path, a
    ``..`` or an empty name (a run directory sent back by a worker is checked with it)."""
    p = PurePosixPath(name)
    if not name or p.is_absolute() or any(part in ("", ".", "..") for part in p.parts):
        raise ValueError(f"refused a file name outside the run directory: {name!r}")
    return p


def read_files(run_dir: Path) -> dict[str, bytes]:
    """Every file of a run directory, by its relative ``/``-separated path."""
    return {p.relative_to(run_dir).as_posix(): p.read_bytes()
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


def store_run(out: Path, job: Job, files: Mapping[str, bytes]) -> Path:
    """Write a job's run directory sent back as ``files`` into ``DIR/runs/<job>``, replacing an
    unfinished try: written under a hidden name, then renamed, so a reader (and a resumed sweep)
    sees the whole run directory or none."""
    runs = out / "runs"
    target, incoming = runs / job.name, runs / f".{job.name}.incoming"
    paths = {name: safe_relative(name) for name in files}
    shutil.rmtree(incoming, ignore_errors=True)
    try:
        incoming.mkdir()
        for name, data in files.items():
            dest = incoming.joinpath(*paths[name].parts)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(data)
        shutil.rmtree(target, ignore_errors=True)
        os.replace(incoming, target)
    except BaseException:
        shutil.rmtree(incoming, ignore_errors=True)
        raise
    return target


def sweep_job_file(out: Path, job: Job) -> Path:
    """``DIR/jobs/<job>.toml``: the job's scenario file."""
    return out / "jobs" / f"{job.name}.toml"


def local_command(sweep: Sweep, job: Job, out: Path) -> list[str]:
    """The ``formation run`` argv of a job run on this machine into ``DIR/runs/<job>``."""
    return job_command(sweep_job_file(out, job), out / "runs" / job.name, sweep.clock,
                       sweep.duration_s)


__all__ = ["JOB_FILE", "ClusterLost", "guarded", "job_command", "job_done", "local_command",
           "read_files", "record_job", "safe_relative", "store_run", "sweep_job_file"]
