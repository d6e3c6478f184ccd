"""Sweeps on a Dask cluster (``formation sweep --scheduler``, formation/sweep/cluster.py).

A real ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1: the 2 x 2 jitter x loss
sweep gives the same results table, byte for byte, as ``--jobs 2`` here, and resumes; a worker
killed in the middle of a job has its job run again elsewhere, once. A scheduler that cannot be
reached (nothing listening, a peer that never answers, one that is not Dask) is an error within
the connect timeout, exit 2, with nothing written; so is ``--clock real``. The slow test runs the
scheduler, each worker and the client in network namespaces of their own.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from formation.cli.app import main
from formation.exit_codes import ExitCode
from formation.scenario.document import packaged_scenario
from tests.helpers.dask_cluster import DaskCluster, job_processes
from tests.helpers.e2e import ROOT
from tests.helpers.netns import Hosts, unavailable_reason

pytest.importorskip("distributed", reason="the cluster extra (dask[distributed]) is needed")

JL = packaged_scenario("jitter_loss")
JIT = "links.0.impairment.jitter.high_s"
LOSS = "links.0.impairment.loss.p"
SWEEP_2X2 = ["--set", f"{JIT}=0,0.04", "--set", f"{LOSS}=0,0.05", "--duration", "3",
             "--inprocess"]
JOBS = ("000", "001", "002", "003")


def sweep_args(out: Path, *extra: str) -> list[str]:
    return ["sweep", str(JL), *SWEEP_2X2, *extra, "--out", str(out)]


def job_info(out: Path, job: str) -> dict:
    return json.loads((out / "runs" / job / "job.json").read_text())


@pytest.fixture(scope="module")
def local_2x2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 2 x 2 sweep run here, ``--jobs 2``: what the cluster must reproduce."""
    out = tmp_path_factory.mktemp("local") / "sw"
    assert main(sweep_args(out, "--jobs", "2", "--quiet")) == 0
    return out


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaskCluster]:
    with DaskCluster(tmp_path_factory.mktemp("dask")) as c:
        yield c


# ------------------------------------------------------------------------------ the cluster
@pytest.mark.integration
@pytest.mark.timeout(600)
@pytest.mark.slow
def test_cluster_sweep_equals_local_and_resumes(cluster: DaskCluster, local_2x2: Path,
                                                tmp_path: Path,
                                                capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "sw"
    assert main(sweep_args(out, "--scheduler", cluster.address)) == 0, capsys.readouterr()
    text = capsys.readouterr().out
    assert "2 worker(s)" in text
    # the results table: the same bytes as the local executor's (and the CSV too)
    assert (out / "results.parquet").read_bytes() == (local_2x2 / "results.parquet").read_bytes()
    assert (out / "results.csv").read_bytes() == (local_2x2 / "results.csv").read_bytes()
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["job"] for r in rows] == list(JOBS) and all(r["exit_code"] == 0 for r in rows)
    # each job: a whole run directory, sent back by the worker that ran it
    workers = set()
    for job in JOBS:
        info = job_info(out, job)
        assert info["executor"] == "dask" and info["exit_code"] == 0
        workers.add(info["worker"])
        for rel in ("meta.json", "metrics.json", "cars/L.parquet", "cars/F1.parquet",
                    "links/L__F1.parquet"):
            assert (out / "runs" / job / rel).is_file(), (job, rel)
        assert (json.loads((out / "runs" / job / "scenario.resolved.json").read_text())
                ["sweep"]["job"] == job)
        local = local_2x2 / "runs" / job
        for rel in ("meta.json", "cars/L.parquet", "cars/F1.parquet", "links/L__F1.parquet"):
            assert (out / "runs" / job / rel).read_bytes() == (local / rel).read_bytes(), rel
    assert len(workers) == 2, workers  # both workers took jobs
    assert not list((out / "runs").glob(".*"))  # nothing half-stored
    # resume: a job without a finished record runs again, on the cluster, and only it
    (out / "runs" / "002" / "job.json").unlink()
    before = {j: (out / "runs" / j / "job.json").stat().st_mtime_ns for j in ("000", "003")}
    assert main(sweep_args(out, "--scheduler", cluster.address)) == 0
    assert "3 already done" in capsys.readouterr().out
    assert job_info(out, "002")["executor"] == "dask"
    assert before == {j: (out / "runs" / j / "job.json").stat().st_mtime_ns for j in before}
    assert (out / "results.parquet").read_bytes() == (local_2x2 / "results.parquet").read_bytes()
    # and across executors: a sweep begun here finishes on the cluster
    mixed = tmp_path / "mixed"
    shutil.copytree(local_2x2, mixed)
    (mixed / "runs" / "001" / "job.json").unlink()
    assert main(sweep_args(mixed, "--scheduler", cluster.address, "--quiet")) == 0
    assert [job_info(mixed, j)["executor"] for j in JOBS] == ["local", "dask", "local", "local"]
    assert (mixed / "results.parquet").read_bytes() == (
        local_2x2 / "results.parquet").read_bytes()


@pytest.mark.integration
@pytest.mark.slow
def test_worker_killed_mid_job_reruns_it_once(cluster: DaskCluster, tmp_path: Path) -> None:
    out = tmp_path / "sw"
    cmd = [sys.executable, "-m", "formation", "sweep", str(JL), "--set", f"{LOSS}=0,0.05",
           "--duration", "4", "--inprocess", "--scheduler", cluster.address, "--out", str(out)]
    with open(tmp_path / "sweep.log", "wb") as log:
        sweep = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                 stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        job: dict[int, int] = {}
        while not job:  # job 000's formation run process on a worker
            assert sweep.poll() is None, (tmp_path / "sweep.log").read_text()
            assert time.monotonic() < deadline, "job 000 never started on a worker"
            job = job_processes("formation-job-000-")
            time.sleep(0.05)
        (pid, worker_pid), = job.items()
        time.sleep(1.0)  # well inside the job (a 4 s run and its figures)
        assert pid in job_processes("formation-job-000-"), "the job ended before the kill"
        os.kill(worker_pid, signal.SIGKILL)  # the worker process dies in the middle of the job
        deadline = time.monotonic() + 15  # its job process goes with it (PR_SET_PDEATHSIG)
        while pid in job_processes("formation-job-000-"):
            assert time.monotonic() < deadline, "the killed worker's job process kept running"
            time.sleep(0.05)
        assert sweep.wait(timeout=240) == 0, (tmp_path / "sweep.log").read_text()
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.wait()
    text = (tmp_path / "sweep.log").read_text()
    assert text.count("#0 000 done") == 1 and text.count("#1 001 done") == 1, text
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["job"] for r in rows] == ["000", "001"]
    assert all(r["exit_code"] == 0 for r in rows), rows
    info = job_info(out, "000")
    assert info["worker_pid"] != worker_pid  # run again by another worker process
    assert (out / "runs" / "000" / "meta.json").is_file()
    assert not list((out / "runs").glob(".*"))


@pytest.mark.integration
@pytest.mark.slow
def test_scheduler_lost_mid_sweep_exits_1_and_keeps_what_came_back(tmp_path: Path) -> None:
    with DaskCluster(tmp_path / "dask") as c:
        out = tmp_path / "sw"
        cmd = [sys.executable, "-m", "formation", *sweep_args(out, "--scheduler", c.address)]
        with open(tmp_path / "sweep.log", "wb") as log:
            sweep = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                     stdin=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 120
            while not job_processes(str(c.root)):
                assert sweep.poll() is None, (tmp_path / "sweep.log").read_text()
                assert time.monotonic() < deadline, "no job started on a worker"
                time.sleep(0.05)
            os.killpg(c.procs["scheduler"].pid, signal.SIGKILL)
            rc = sweep.wait(timeout=120)
        finally:
            if sweep.poll() is None:
                sweep.kill()
                sweep.wait()
    text = (tmp_path / "sweep.log").read_text()
    assert rc == ExitCode.FAILED, text
    assert f"lost the connection to the Dask scheduler at {c.address}" in text
    assert "run the same command again to resume" in text and "Traceback" not in text, text
    assert not (out / "results.parquet").exists()  # written when the sweep completes
    assert not list((out / "runs").glob(".*"))  # nothing half-stored
    assert (out / "sweep.json").is_file()  # resumable


# ------------------------------------------------------------------------------ refusals
def _listener(answer: bytes | None) -> tuple[socket.socket, int, threading.Event]:
    """A TCP server on 127.0.0.1 that accepts and then sends `answer` (None: nothing) and holds
    the connection until the event is set."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    done = threading.Event()

    def serve() -> None:
        conns = []
        srv.settimeout(0.2)
        while not done.is_set():
            try:
                c, _ = srv.accept()
            except OSError:
                continue
            conns.append(c)
            if answer is not None:
                c.sendall(answer)
        for c in conns:
            c.close()

    threading.Thread(target=serve, daemon=True).start()
    return srv, srv.getsockname()[1], done


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("peer", ["nothing", "silent", "not-dask"])
def test_unreachable_scheduler_exits_2_within_the_timeout(peer: str, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    import formation.sweep.cluster  # noqa: F401 - imported before the clock starts

    srv = None
    if peer == "nothing":
        port = _free_port()
    else:
        srv, port, done = _listener(None if peer == "silent" else b"HTTP/1.1 400 Bad\r\n\r\n" * 8)
    out = tmp_path / "sw"
    try:
        t0 = time.monotonic()
        rc = main(sweep_args(out, "--scheduler", f"tcp://127.0.0.1:{port}",
                             "--scheduler-timeout", "2"))
        elapsed = time.monotonic() - t0
    finally:
        if srv is not None:
            done.set()
            srv.close()
    err = capsys.readouterr().err
    assert rc == ExitCode.INVALID == 2
    assert elapsed < 2 + 2.5, elapsed  # the timeout, and the scenario's validation
    assert not out.exists()  # nothing half-written
    assert f"127.0.0.1:{port}" in err and "Traceback" not in err, err
    assert {"nothing": "Connection refused", "silent": "no answer",
            "not-dask": "does not speak the Dask protocol"}[peer] in err, err


def test_scheduler_refusals_exit_2_before_anything(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "sw"
    real = ["sweep", str(JL), "--set", f"{LOSS}=0,0.05", "--clock", "real",
            "--scheduler", "tcp://127.0.0.1:8786", "--out", str(out)]
    assert main(real) == 2
    assert "real-time sweeps run here" in capsys.readouterr().err
    assert main(sweep_args(out, "--scheduler", "tcp://127.0.0.1:8786", "--jobs", "2")) == 2
    assert "give one of them" in capsys.readouterr().err
    for bad, what in (("udp://127.0.0.1:8786", "scheme 'udp'"), ("tcp://127.0.0.1", "port"),
                      ("tcp://:8786", "no host")):
        assert main(sweep_args(out, "--scheduler", bad)) == 2
        assert what in capsys.readouterr().err, bad
    assert main(sweep_args(out, "--scheduler", "tcp://127.0.0.1:8786",
                           "--scheduler-timeout", "0")) == 2
    assert "--scheduler-timeout" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "formation.sweep.cluster", None)  # dask not installed
    assert main(sweep_args(out, "--scheduler", "tcp://127.0.0.1:8786")) == 2
    assert "pip install 'formation[cluster]'" in capsys.readouterr().err
    assert not out.exists()


# ------------------------------------------------------------------------------ namespaces
DOC = ROOT / "docs" / "deployment.md"
DOC_HOSTS = {"10.0.0.1": "scheduler", "10.0.0.2": "w0", "10.0.0.3": "w1", "10.0.0.4": "client"}


def documented_commands() -> dict[str, list[str]]:
    """docs/deployment.md's ``dask:cluster`` block: per host letter, its command."""
    body = DOC.read_text().split("<!-- dask:cluster -->", 1)[1].split("```sh", 1)[1]
    out: dict[str, list[str]] = {}
    host = None
    for line in body.split("```", 1)[0].splitlines():
        m = re.match(r"#\s*host ([A-Z])\b", line.strip())
        if m:
            host = m.group(1)
        elif line.strip() and not line.strip().startswith("#"):
            assert host is not None and host not in out, line
            out[host] = shlex.split(line)
    assert sorted(out) == ["A", "B", "C", "D"], out
    return out


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(900)
def test_documented_cluster_across_network_namespaces(local_2x2: Path, tmp_path: Path) -> None:
    """docs/deployment.md's commands, the scheduler, two workers and the sweep each in a network
    namespace of its own (four hosts on a bridge): the same results table as ``--jobs 2`` here.
    Changed from the document: its addresses (to the namespaces'), ``--duration 8`` to 3 and
    ``--out``; the workers also get ``--local-directory`` (where their scratch files go)."""
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    doc = documented_commands()
    assert doc["D"][:2] == ["formation", "sweep"] and "--scheduler" in doc["D"]
    with Hosts(list(DOC_HOSTS.values())) as hosts:
        def here(argv: list[str]) -> list[str]:
            exe = {"dask": [sys.executable, "-m", "dask"],
                   "formation": [sys.executable, "-m", "formation"]}[argv[0]]
            args = list(argv[1:])
            for example, name in DOC_HOSTS.items():
                args = [a.replace(example, hosts.addr[name]) for a in args]
            return exe + args

        work = tmp_path / "dask"
        commands = {"scheduler": here(doc["A"])}
        for role, letter in (("w0", "B"), ("w1", "C")):
            commands[role] = here(doc[letter]) + ["--local-directory", str(work / role)]
        address = next(a for a in here(doc["B"]) if a.startswith("tcp://"))
        with DaskCluster(work, commands=commands, address=address,
                         wrap=lambda role, argv: hosts.cmd(role, argv)) as c:
            out = tmp_path / "sw"
            sweep = here(doc["D"])
            sweep[sweep.index("--duration") + 1] = "3"
            sweep[sweep.index("--out") + 1] = str(out)
            r = subprocess.run(hosts.cmd("client", sweep), cwd=ROOT, capture_output=True,
                               text=True, timeout=600)
            assert r.returncode == 0, r.stdout + r.stderr
            assert "2 worker(s), 4 thread(s)" in r.stdout
            assert {job_info(out, j)["worker"].rsplit(":", 1)[0] for j in JOBS} == {
                f"tcp://{hosts.addr['w0']}", f"tcp://{hosts.addr['w1']}"}
            assert (out / "results.parquet").read_bytes() == (
                local_2x2 / "results.parquet").read_bytes()
        # the cluster gone: from the client's namespace nothing answers there, exit 2 at once
        none = tmp_path / "none"
        r = subprocess.run(hosts.cmd("client", [*sweep[:sweep.index("--out")], "--out",
                                                str(none), "--scheduler-timeout", "3"]),
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stdout + r.stderr
        assert f"cannot reach the Dask scheduler at {c.address}" in r.stderr, r.stderr
        assert not none.exists()
