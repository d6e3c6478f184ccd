"""Bus peer processes for the integration tests (tests/peers/bus_peer.py)."""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import time

from bus.session import EmbeddedRouter
from tests.helpers.e2e import ROOT

PEER = ROOT / "tests" / "peers" / "bus_peer.py"
PYTHON = sys.executable

SIGKILL_DETECT_BOUND_S = 0.5  # the kernel closes the socket: milliseconds expected


class Peer:
    """A bus_peer.py subprocess in its own process group; stdout read line by line."""

    def __init__(self, args: list[str]) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(
            [PYTHON, str(PEER), *args],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            start_new_session=True, text=True, bufsize=1,
        )
        self.pid = self.proc.pid
        self.lines: list[str] = []
        self._sel = selectors.DefaultSelector()
        assert self.proc.stdout is not None
        self._sel.register(self.proc.stdout, selectors.EVENT_READ)

    def read_until(self, prefix: str, timeout_s: float) -> str | None:
        """Read stdout lines until one starts with `prefix` (returned) or the deadline."""
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            if not self._sel.select(timeout=left):
                continue
            line = self.proc.stdout.readline()
            if not line:
                return None  # EOF: the process ended
            line = line.rstrip("\n")
            self.lines.append(line)
            if line.startswith(prefix):
                return line

    def rest(self, timeout_s: float) -> list[str]:
        """Every remaining stdout line (after the process exited)."""
        assert self.proc.stdout is not None
        out, _ = self.proc.communicate(timeout=timeout_s)
        more = out.splitlines()
        self.lines.extend(more)
        return more

    def signal(self, signum: int) -> None:
        os.kill(self.pid, signum)

    def kill_group(self) -> None:
        """SIGKILL the process group (pgid == pid), then reap. Safe to call twice."""
        if self.proc.returncode is None:
            try:
                os.killpg(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                os.kill(self.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()
        self._sel.close()

    def stderr_text(self) -> str:
        try:
            return self.proc.stderr.read() if self.proc.stderr else ""
        except ValueError:
            return ""


def start_peer(peers: list[Peer], router: EmbeddedRouter, role: str, run_id: str, car: str,
               epoch: float, *extra: str) -> Peer:
    peer = Peer([role, "--connect", router.endpoint, "--run-id", run_id, "--car", car,
                 "--epoch", repr(epoch), *extra])
    peers.append(peer)
    if peer.read_until("READY", timeout_s=15.0) is None:
        raise AssertionError(f"peer {role} not ready; stderr:\n{peer.stderr_text()}")
    return peer
