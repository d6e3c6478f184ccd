"""A real ``dask.distributed`` cluster for tests: ``dask scheduler`` and ``dask worker``
processes, as docs/deployment.md starts them.

`DaskCluster` starts the scheduler on a free port (``--port 0``: the address is read back from
its ``--scheduler-file``), then its workers (one process of one thread each, under a nanny, as
``dask worker`` runs by default), and waits until every worker has registered (its log says so).
Each process runs in a process group of its own; `close()` ends every group it started, by its
id (SIGTERM, then SIGKILL), on every path. ``wrap`` runs a process elsewhere, e.g. inside a
network namespace (``tests.helpers.netns.Hosts.cmd``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

Wrap = Callable[[str, list[str]], list[str]]  # (role, argv) -> the argv to start
START_TIMEOUT_S = 90.0  # scheduler up and every worker registered, s (a loaded 2-core machine)


def _plain(role: str, argv: list[str]) -> list[str]:
    return argv


@dataclass
class DaskCluster:
    """A scheduler and `n_workers` workers on `host`, their files under `root`.

    ``hosts``: per role (``scheduler``, ``w0``, ``w1``, ...) the address it listens on
    (default: `host` for every one).
    """

    root: Path
    n_workers: int = 2
    host: str = "127.0.0.1"
    wrap: Wrap = _plain
    hosts: dict[str, str] = field(default_factory=dict)
    address: str = ""
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    #: Given commands instead (docs/deployment.md's): the scheduler's, then per worker role its
    #: own; ``address`` must then be the scheduler's (readiness: its log says so).
    commands: dict[str, list[str]] = field(default_factory=dict)

    def __enter__(self) -> DaskCluster:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _host(self, role: str) -> str:
        return self.hosts.get(role, self.host)

    def log(self, role: str) -> Path:
        return self.root / f"{role}.log"

    def _start(self, role: str, argv: list[str]) -> None:
        with open(self.log(role), "wb") as log:
            self.procs[role] = subprocess.Popen(
                self.wrap(role, argv), stdout=log, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, cwd=self.root, start_new_session=True)

    def start(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        if self.commands:
            self._start_given()
            return
        sched_file = self.root / "scheduler.json"
        self._start("scheduler", [sys.executable, "-m", "dask", "scheduler",
                                  "--host", self._host("scheduler"), "--port", "0",
                                  "--no-dashboard", "--scheduler-file", str(sched_file)])
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.address:
            self._check_alive(deadline, "the scheduler to write its address")
            try:
                self.address = str(json.loads(sched_file.read_text())["address"])
            except (OSError, ValueError, KeyError):
                time.sleep(0.1)
        for i in range(self.n_workers):
            self.start_worker(f"w{i}")
        self.wait_workers(list(self.workers), deadline)

    def _start_given(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        assert self.address, "give the scheduler's address with its command"
        self._start("scheduler", self.commands["scheduler"])
        while b"Scheduler at:" not in self.log("scheduler").read_bytes():
            self._check_alive(deadline, "the scheduler to listen")
            time.sleep(0.1)
        for role, argv in self.commands.items():
            if role != "scheduler":
                self._start(role, argv)
        self.wait_workers(list(self.workers), deadline)

    @property
    def workers(self) -> list[str]:
        return [r for r in self.procs if r != "scheduler"]

    def start_worker(self, role: str) -> None:
        (self.root / role).mkdir(exist_ok=True)
        self._start(role, [sys.executable, "-m", "dask", "worker", self.address,
                           "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                           "--name", role, "--host", self._host(role),
                           "--local-directory", str(self.root / role),
                           "--death-timeout", "60"])

    def _check_alive(self, deadline: float, what: str) -> None:
        for role, p in self.procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"dask {role} exited ({p.returncode}) while waiting for "
                                   f"{what}:\n{self.log(role).read_text(errors='replace')}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"waited {START_TIMEOUT_S:g} s for {what}")

    def wait_workers(self, roles: Sequence[str], deadline: float) -> None:
        """Until each worker's log says it registered with the scheduler."""
        for role in roles:
            while b"Registered to:" not in self.log(role).read_bytes():
                self._check_alive(deadline, f"worker {role} to register")
                time.sleep(0.1)

    def close(self) -> None:
        """End every process group started here (SIGTERM, 10 s, then SIGKILL), workers first."""
        order = [r for r in self.procs if r != "scheduler"] + ["scheduler"]
        procs = [self.procs[r] for r in order if r in self.procs]
        for p in procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
            try:  # the group: a nanny's worker process, or a job it left
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
        self.procs.clear()


def job_processes(marker: str) -> dict[int, int]:
    """PID -> parent PID of every ``formation run`` process whose command line holds `marker`
    (a worker's job runs under ``<local directory>/formation-job-<job>-...``)."""
    out: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        text = [a.decode(errors="replace") for a in argv]
        if "formation" in text and "run" in text and any(marker in a for a in text):
            out[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    return out


__all__ = ["START_TIMEOUT_S", "DaskCluster", "job_processes"]
