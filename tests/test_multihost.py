"""Multi-host runs on real network interfaces: three network namespaces joined by a bridge.

Host A (``10.211.0.1``) runs the router and the recorder, hosts B and C one car each, started with
*exactly* the commands of docs/deployment.md's "Several machines" section: the test reads them
from its ``multihost:plain`` and ``multihost:secure`` blocks, runs each in the namespace its
``# host X`` comment names, in a scratch directory that links ``scenarios/``, and changes only
the document's example address (10.0.0.1 -> host A's) and the duration (``FORMATION_DURATION_S``,
a documented override). A run must end with every process exiting 0 and a follower that
received the leader's poses over the bridge and converges.

Also: a car told to be a peer (``FORMATION_ZENOH_MODE=peer``) of a remote router is refused
within 10 s with what to do, and ``FORMATION_ZENOH_MODE=client`` with ``--connect`` works (the
environment and the flags merge, flags win).

Needs root and ``ip netns`` (skipped otherwise, with the reason); namespaces are named with this
process's PID and always removed (`tests.helpers.netns`).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from formation.rundir.directory import read_json
from tests.helpers.netns import Hosts, unavailable_reason

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "deployment.md"
EXAMPLE_ADDRESS = "10.0.0.1"
DURATION_S = 4.0
READY = "formation router listening on "
RUN_TIMEOUT_S = 120.0

_REASON = unavailable_reason()
if _REASON is not None:
    pytestmark.append(pytest.mark.skip(reason=_REASON))


@dataclass
class Step:
    host: str  # "A", "B", "C", or "any"
    argv: list[str]


def readme_steps(block: str) -> list[Step]:
    """The commands of docs/deployment.md's block after ``<!-- multihost:<block> -->``."""
    text = DOC.read_text()
    marker = f"<!-- multihost:{block} -->"
    assert marker in text, f"docs/deployment.md has no {marker} block"
    body = text.split(marker, 1)[1].split("```sh", 1)[1].split("```", 1)[0]
    steps, host = [], None
    for line in body.splitlines():
        line = line.strip()
        if not line:
            continue
        m = re.match(r"#\s*(?:host\s+([A-Z])|(any host))", line)
        if m:
            host = m.group(1) or "any"
            continue
        if line.startswith("#"):
            continue
        assert host is not None, f"{DOC.name} {block}: command before a '# host' line: {line}"
        steps.append(Step(host, shlex.split(line)))
    assert steps, f"{DOC.name} {block}: no commands"
    return steps


def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FORMATION_")}
    env.update({"PYTHONUNBUFFERED": "1", "FORMATION_DURATION_S": repr(DURATION_S)})
    env.update(extra or {})
    return env


class Deployment:
    """Runs the documented steps in namespaces; every process it starts is ended by PID."""

    def __init__(self, hosts: Hosts, work: Path, env: dict[str, str]) -> None:
        self.hosts, self.work, self.env = hosts, work, env
        self.procs: list[tuple[str, subprocess.Popen[bytes], Path]] = []

    def argv(self, step: Step) -> list[str]:
        assert step.argv[0] == "formation", step.argv
        args = [a.replace(EXAMPLE_ADDRESS, self.hosts.addr["a"]) for a in step.argv[1:]]
        return [sys.executable, "-m", "formation", *args]

    def run(self, step: Step) -> subprocess.Popen[bytes]:
        name = f"{len(self.procs)}-{step.argv[1]}-{step.host}"
        log = self.work / f"{name}.log"
        argv = self.argv(step)
        if step.host != "any":
            argv = self.hosts.cmd(step.host.lower(), argv)
        with open(log, "wb") as out:
            proc = subprocess.Popen(argv, cwd=self.work, env=self.env, stdout=out,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.procs.append((name, proc, log))
        return proc

    def wait_ready(self, log: Path, proc: subprocess.Popen[bytes], timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while READY not in log.read_text(errors="replace"):
            assert proc.poll() is None, log.read_text(errors="replace")
            assert time.monotonic() < deadline, f"router not ready: {log.read_text()}"
            time.sleep(0.05)

    def logs(self) -> str:
        return "\n".join(f"--- {n} (rc {p.poll()})\n{log.read_text(errors='replace')[-1500:]}"
                         for n, p, log in self.procs)

    def close(self) -> None:
        for _, proc, _ in self.procs:
            if proc.poll() is None:
                proc.terminate()
        for _, proc, _ in self.procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


def _deploy(tmp_path: Path, block: str, env_extra: dict[str, str] | None = None) -> dict:
    work = tmp_path / block
    work.mkdir()
    (work / "scenarios").symlink_to(ROOT / "scenarios")
    with Hosts(["a", "b", "c"]) as hosts:
        dep = Deployment(hosts, work, _env(env_extra))
        try:
            long_running: list[subprocess.Popen[bytes]] = []
            recorder = None
            for step in readme_steps(block):
                proc = dep.run(step)
                role = step.argv[1]
                if role == "pki":
                    assert proc.wait(timeout=60) == 0, dep.logs()
                elif role == "router":
                    dep.wait_ready(dep.procs[-1][2], proc)
                else:
                    long_running.append(proc)
                    if role == "record":
                        recorder = proc
            assert recorder is not None
            try:
                rc = recorder.wait(timeout=RUN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                raise AssertionError(f"recorder still running:\n{dep.logs()}") from None
            for proc in long_running:
                proc.wait(timeout=30)
            codes = [p.returncode for p in long_running]
            assert rc == 0 and codes == [0] * len(codes), dep.logs()
        finally:
            dep.close()
    runs = sorted((work / "runs").glob("*/metrics.json"))
    assert runs, f"no metrics.json under {work / 'runs'}"
    return read_json(runs[0])


def _assert_converged(metrics: dict) -> None:
    link = metrics["links"]["L->F1"]
    assert link["samples"] >= 0.8 * DURATION_S * 100, link  # L's 100 Hz poses crossed hosts
    # the pose key is best effort (congestion control DROP): a loaded 2-core machine loses a few
    # (measured 0-1.6 % here while other test suites ran), a broken path loses them all
    assert link["rejected_total"] == 0 and link["lost"] <= 0.05 * link["samples"], link
    f1 = metrics["cars"]["F1"]
    assert f1["t_end_s"] >= DURATION_S - 0.05
    assert 0 < f1["rms_error_m"] < 0.2, f1  # a converging follower (the harness: ~0.08 m)
    print(f"\nF1 rms {f1['rms_error_m']:.4g} m; link L->F1 samples {link['samples']}, lost "
          f"{link['lost']}, latency p50 {link['latency_p50_s']} s p99 {link['latency_p99_s']} s")


def test_the_readme_plain_commands_run_across_three_hosts(tmp_path: Path) -> None:
    _assert_converged(_deploy(tmp_path, "plain"))


def test_the_readme_secure_commands_run_across_three_hosts(tmp_path: Path) -> None:
    _assert_converged(_deploy(tmp_path, "secure"))


def test_client_mode_from_the_environment_with_connect_flags(tmp_path: Path) -> None:
    _assert_converged(_deploy(tmp_path, "plain", {"FORMATION_ZENOH_MODE": "client"}))


def test_a_peer_of_a_remote_router_is_refused_at_once_with_what_to_do(tmp_path: Path) -> None:
    car = next(s for s in readme_steps("plain") if s.argv[1] == "car")
    (tmp_path / "scenarios").symlink_to(ROOT / "scenarios")
    with Hosts(["a", "b"]) as hosts:
        dep = Deployment(hosts, tmp_path, _env({"FORMATION_ZENOH_MODE": "peer"}))
        try:
            t0 = time.monotonic()
            proc = dep.run(car)
            rc = proc.wait(timeout=30)
            elapsed = time.monotonic() - t0
        finally:
            dep.close()
    out = dep.procs[0][2].read_text()
    assert rc == 2 and elapsed < 10.0, (rc, elapsed, out)
    assert "--mode client" in out and "FORMATION_ZENOH_LISTEN" in out, out
