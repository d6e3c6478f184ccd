"""Sweep jobs on an existing ``dask.distributed`` cluster: ``formation sweep ... --scheduler ADDR``.

A job is a pure function of its `JobSpec`: the job's scenario file text (the sweep's scenario
with the job's overrides, ``DIR/jobs/<job>.toml``), the clock (``inprocess`` or ``virtual``), the
sweep's ``--duration``, the ``FORMATION_*`` settings of the ``formation sweep`` process and the
formation version. :func:`run_job` runs on a worker: the job's ``formation run`` in a process of
its own (``formation/sweep/jobs.py``: the same command as the local executor's), into a
temporary run directory under the worker's local directory, and returns the whole run directory
as bytes (`JobOutcome`). A rerun anywhere gives the same run directory, so the same results row.

The run directory comes back to the client, not through a shared filesystem: the client writes
it into ``DIR/runs/<job>/`` as it arrives (``jobs.store_run``: complete or not at all) and
records it like a local job. The workers need formation installed (the same version: a worker
of another version fails the job, naming both), and nothing else in common with the client.

- A worker that dies mid-job: the scheduler runs the job again on another worker (up to its
  ``distributed.scheduler.allowed-failures``, default 3; after that the job fails with
  ``KilledWorker``, recorded as failed), and the dying worker's job process gets SIGTERM
  (``jobs.guarded``). Only the result of the run that finished reaches the client, once.
- A scheduler that cannot be reached: `SchedulerError` within the connect timeout, before the
  sweep directory is touched.
- The scheduler lost part way: `ClusterLost` (``formation sweep`` exits 1); the jobs that came
  back are kept, and the same command resumes.
- An interrupt: the jobs are cancelled, their processes on the workers ended (:func:`stop_jobs`
  through ``Client.run``), and the client closed; finished jobs are kept (resumable).
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import socket
import subprocess
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from distributed import Client, as_completed, get_worker
from distributed.client import FutureCancelledError
from distributed.comm import connect as comm_connect
from distributed.comm import parse_address, parse_host_port
from distributed.security import Security

from formation.settings import load_settings
from formation.sweep.jobs import (
    ClusterLost,
    guarded,
    job_command,
    read_files,
    record_job,
    store_run,
    sweep_job_file,
)
from formation.sweep.spec import PARALLEL_CLOCKS, Job, Sweep
from formation.version import VERSION

Say = Callable[[str], None]


class SchedulerError(ValueError):
    """The Dask scheduler cannot be reached (or dask is not installed); the message says why."""


@dataclass(frozen=True)
class JobSpec:
    """Everything a job is (module docstring): what :func:`run_job` is a function of."""

    name: str
    scenario_toml: str
    clock: str
    duration_s: float | None
    environ: Mapping[str, str]  # FORMATION_* variables of the sweep
    formation_version: str
    token: str  # the sweep call's id: stop_jobs(token) ends its processes


@dataclass(frozen=True)
class JobOutcome:
    """What a worker sends back: the run directory (relative path -> bytes) and its account."""

    name: str
    exit_code: int
    started_unix_s: float
    wall_s: float  # the formation run process's wall time, s
    command: list[str]
    worker: str  # the worker's address
    host: str  # the worker's host name
    pid: int  # the worker's process id
    files: dict[str, bytes]
    log: bytes  # the formation run process's output


# ------------------------------------------------------------------------------ worker side
_RUNNING: dict[str, set[subprocess.Popen[bytes]]] = {}
_RUNNING_LOCK = threading.Lock()


def _local_directory() -> str | None:
    try:
        return str(get_worker().local_directory)
    except ValueError:  # not in a worker (called directly)
        return None


def run_job(spec: JobSpec) -> JobOutcome:
    """Run one job here and return its run directory (module docstring). RuntimeError if this
    formation is not the client's version."""
    if spec.formation_version != VERSION:
        raise RuntimeError(f"job {spec.name}: this worker has formation {VERSION}, the sweep "
                           f"{spec.formation_version}: install the same version on every worker")
    if spec.clock not in PARALLEL_CLOCKS:
        raise RuntimeError(f"job {spec.name}: clock {spec.clock!r} does not run on a cluster")
    env = load_settings(spec.environ).child_environ()
    try:
        worker = str(get_worker().address)
    except ValueError:
        worker = socket.gethostname()
    with tempfile.TemporaryDirectory(prefix=f"formation-job-{spec.name}-",
                                     dir=_local_directory()) as tmp:
        root = Path(tmp)
        (root / "jobs").mkdir()
        (root / "runs").mkdir()
        scenario = root / "jobs" / f"{spec.name}.toml"
        scenario.write_text(spec.scenario_toml, encoding="utf-8")
        run_dir = root / "runs" / spec.name
        cmd = job_command(scenario, run_dir, spec.clock, spec.duration_s)
        t0, started = time.monotonic(), time.time()
        with open(root / "job.log", "wb") as log:
            proc = subprocess.Popen(guarded(cmd), stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=env)
            with _RUNNING_LOCK:
                _RUNNING.setdefault(spec.token, set()).add(proc)
            try:
                rc = proc.wait()
            finally:
                with _RUNNING_LOCK:
                    _RUNNING.get(spec.token, set()).discard(proc)
        wall = time.monotonic() - t0
        files = read_files(run_dir) if run_dir.is_dir() else {}
        return JobOutcome(spec.name, rc, started, wall, cmd, worker, socket.gethostname(),
                          os.getpid(), files, (root / "job.log").read_bytes())


def stop_jobs(token: str) -> int:
    """End (SIGTERM) the job processes of sweep call `token` running in this process; their
    count. Run on every worker by the client on an interrupt."""
    with _RUNNING_LOCK:
        procs = list(_RUNNING.pop(token, ()))
    for p in procs:
        if p.poll() is None:
            p.terminate()
    return len(procs)


# ------------------------------------------------------------------------------ client side
SCHEMES = ("tcp", "tls")  # the scheduler addresses formation sweep --scheduler takes


def _host_port(address: str) -> tuple[str, str, int]:
    """``(scheme, host, port)`` of a ``tcp://HOST:PORT`` or ``tls://HOST:PORT`` address (a bare
    ``HOST:PORT`` is tcp); `SchedulerError` for anything else."""
    expected = "expected tcp://HOST:PORT or tls://HOST:PORT"
    try:
        scheme, location = parse_address(address)
        if scheme not in SCHEMES:
            raise ValueError(f"scheme {scheme!r}")
        host, port = parse_host_port(location)
    except (ValueError, TypeError) as exc:
        raise SchedulerError(f"--scheduler {address!r}: {exc} ({expected})") from None
    if not host:
        raise SchedulerError(f"--scheduler {address!r}: no host ({expected})")
    return scheme, host, int(port)


async def _identity(address: str, timeout_s: float) -> dict[str, Any]:
    """The scheduler's ``identity`` answer over one Dask connection (the security settings of
    the dask configuration, as a Client's)."""
    comm = await comm_connect(address, timeout=timeout_s,
                              **Security().get_connection_args("client"))
    try:
        await comm.write({"op": "identity", "reply": True})
        answer = await comm.read()
    finally:
        comm.abort()
    return answer if isinstance(answer, dict) else {}


def _check_scheduler(address: str, timeout_s: float) -> None:
    """Connect to `address` and ask it who it is, all within `timeout_s`: `SchedulerError` if
    nothing listens there, the connection hangs, or what answers is not a Dask scheduler."""
    _, host, port = _host_port(address)
    t0 = time.monotonic()
    try:  # a refused connection fails at once (dask's own connect retries until the timeout)
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        raise SchedulerError(f"cannot reach the Dask scheduler at {address} within "
                             f"{timeout_s:g} s: {exc}") from None
    left = max(0.1, timeout_s - (time.monotonic() - t0))
    try:
        answer = asyncio.run(asyncio.wait_for(_identity(address, left), left))
    except Exception as exc:  # noqa: BLE001 - a timeout, a closed or garbled connection
        if isinstance(exc, TimeoutError):
            what = "no answer"
        elif isinstance(exc, OSError):  # distributed's CommClosedError included
            what = f"{type(exc).__name__}: {exc}"
        else:  # e.g. a length prefix read from another protocol's bytes
            what = f"what answers does not speak the Dask protocol: {type(exc).__name__}"
        raise SchedulerError(f"no Dask scheduler answered at {address} within {timeout_s:g} s "
                             f"({what})") from None
    if answer.get("type") != "Scheduler":
        raise SchedulerError(f"{address} answered, but not as a Dask scheduler "
                             f"(type {answer.get('type')!r})")


def quiet_dask_logs() -> None:
    """Let only CRITICAL records of dask.distributed's own loggers through in this process: the
    sweep reports what happens to its jobs itself (``--log-level debug`` keeps them)."""
    for name in ["distributed", *logging.root.manager.loggerDict]:
        if name == "distributed" or name.startswith("distributed."):
            logging.getLogger(name).setLevel(logging.CRITICAL)


def connect(address: str, timeout_s: float) -> Client:
    """A client of the scheduler at `address`; `SchedulerError` within about `timeout_s` s
    if there is none there."""
    t0 = time.monotonic()
    _check_scheduler(address, timeout_s)
    left = max(1.0, timeout_s - (time.monotonic() - t0))
    try:
        return Client(address, timeout=left, set_as_default=False)
    except Exception as exc:  # noqa: BLE001 - it answered a moment ago: say what happened
        raise SchedulerError(f"the Dask scheduler at {address} answered, then a client could "
                             f"not connect within {timeout_s:g} s ({type(exc).__name__}: "
                             f"{exc})") from None


def _spec(sweep: Sweep, out: Path, job: Job, environ: Mapping[str, str], token: str) -> JobSpec:
    return JobSpec(job.name, sweep_job_file(out, job).read_text(encoding="utf-8"), sweep.clock,
                   sweep.duration_s, dict(environ), VERSION, token)


def _workers(client: Client) -> tuple[int, int]:
    info = client.scheduler_info()
    workers = info.get("workers", {})
    return len(workers), sum(int(w.get("nthreads", 0)) for w in workers.values())


def run_on_cluster(client: Client, sweep: Sweep, out: Path, todo: list[Job],
                   environ: Mapping[str, str], say: Say) -> dict[str, int]:
    """Run `todo` on the cluster, storing each job's run directory as it finishes; the exit
    code of each job (-1: it failed on the cluster and left no run directory)."""
    token = uuid.uuid4().hex[:12]
    n_workers, n_threads = _workers(client)
    say(f"[sweep] scheduler {client.scheduler.address}: {n_workers} worker(s), "
        f"{n_threads} thread(s)" + ("; waiting for workers" if not n_workers else ""))
    futures = {}
    for i, job in enumerate(todo):
        vals = " ".join(f"{k}={v!r}" for k, v in job.values.items())
        say(f"[sweep] #{job.index} {job.name}: {vals} seed={job.seed} (submitted)")
        fut = client.submit(run_job, _spec(sweep, out, job, environ, token),
                            key=f"formation-job-{job.name}-{token}", pure=False,
                            priority=len(todo) - i)
        futures[fut] = job
    codes: dict[str, int] = {}
    try:
        with client.as_current():  # as_completed finds its client here (not set as default)
            finished = as_completed(list(futures))
        for fut in finished:
            job = futures[fut]
            try:
                outcome: JobOutcome = fut.result()
            except FutureCancelledError as exc:
                if exc.reason != "scheduler-connection-lost":
                    raise
                raise ClusterLost(
                    f"lost the connection to the Dask scheduler at {client.scheduler.address}; "
                    f"{len(codes)} of {len(todo)} job(s) came back before that and are kept: "
                    f"run the same command again to resume") from None
            except Exception as exc:  # noqa: BLE001 - the job failed on the cluster: say why
                codes[job.name] = -1
                text = f"job {job.name} failed on the cluster: {type(exc).__name__}: {exc}\n"
                (out / "logs" / f"{job.name}.log").write_text(text, encoding="utf-8")
                say(f"[sweep] #{job.index} {job.name}: {text.strip()}")
            else:
                codes[job.name] = _store(out, job, outcome)
                status = ("ok" if outcome.exit_code == 0
                          else f"exit {outcome.exit_code} (see logs/{job.name}.log)")
                say(f"[sweep] #{job.index} {job.name} done in {outcome.wall_s:.1f} s on "
                    f"{outcome.worker}: {status}")
            fut.release()
    except BaseException:
        client.cancel(list(futures))
        try:
            client.run(stop_jobs, token, on_error="return")
        except Exception:  # noqa: BLE001 - best effort: the guard ends them with their worker
            pass
        raise
    return codes


def _store(out: Path, job: Job, outcome: JobOutcome) -> int:
    if outcome.name != job.name:
        raise ValueError(f"job {job.name}: a worker sent back job {outcome.name!r}")
    (out / "logs" / f"{job.name}.log").write_bytes(outcome.log)
    if outcome.files:
        store_run(out, job, outcome.files)
    else:  # as a local job that wrote no run directory: none, and no job.json
        shutil.rmtree(out / "runs" / job.name, ignore_errors=True)
    record_job(out, job, outcome.exit_code, outcome.started_unix_s, outcome.wall_s,
               outcome.command, executor="dask", worker=outcome.worker,
               worker_host=outcome.host, worker_pid=outcome.pid)
    return outcome.exit_code


__all__ = ["JobOutcome", "JobSpec", "SchedulerError", "connect", "quiet_dask_logs", "run_job",
           "run_on_cluster", "stop_jobs"]
