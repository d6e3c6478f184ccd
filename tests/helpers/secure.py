"""Attackers and a secure router process for the secure-profile tests (real sessions, real TLS).

- `start_router`: ``formation router --pki DIR --scenario FILE --listen tls/...`` as a process;
  its bound endpoint is read from its ready line, its output kept in a log file.
- `try_join`: open a client session with given TLS files (or none, over tcp): the error, or None
  if it joined.
- `Spoofer`: a thread that, every 4 ms, publishes well-formed pose samples in a victim's name (next
  sequence numbers, plausible times, positions 1 m off), both as plain puts and through a
  declared publisher, and a ``stop`` control message every 0.1 s.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from bus.config import BusSettings, TlsFiles
from bus.keys import RunKeys
from bus.messages import Control, PoseSample, encode
from bus.session import close_quietly
from formation.process.router import READY_PREFIX

FORMATION = [sys.executable, "-m", "formation"]


def start_router(pki: Path, scenario: Path, log: Path, listen: str = "tls/127.0.0.1:0",
                 timeout_s: float = 20.0) -> tuple[subprocess.Popen[bytes], str]:
    """Start a secure router process; (process, endpoint). The caller ends it (by PID)."""
    out = open(log, "wb")  # noqa: SIM115 - handed to the child, closed below
    proc = subprocess.Popen([*FORMATION, "router", "--listen", listen, "--pki", str(pki),
                             "--scenario", str(scenario)], stdout=out, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)
    out.close()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        for line in log.read_text(errors="replace").splitlines():
            if line.startswith(READY_PREFIX):
                return proc, line[len(READY_PREFIX):].strip()
        time.sleep(0.05)
    stop_process(proc)
    raise RuntimeError(f"router did not start: {log.read_text(errors='replace')[-2000:]}")


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    """SIGTERM, then SIGKILL after `timeout_s`; the exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout_s)
    return int(proc.returncode)


def client_settings(endpoint: str, tls: TlsFiles | None, timeout_ms: int = 1500) -> BusSettings:
    return BusSettings(mode="client", connect=[endpoint], tls=tls, connect_timeout_ms=timeout_ms)


def try_join(endpoint: str, tls: TlsFiles | None, timeout_ms: int = 1500) -> str | None:
    """Open (and close) a client session; the error text if it was refused, None if it joined."""
    try:
        session = zenoh.open(client_settings(endpoint, tls, timeout_ms).to_zenoh_config())
    except Exception as exc:  # noqa: BLE001 - the refusal is the expected outcome
        return f"{type(exc).__name__}: {exc}"
    close_quietly(session)
    return None


class Spoofer(threading.Thread):
    """Publishes in `victim`'s name on `keys` through a session with `tls` (see module doc)."""

    def __init__(self, endpoint: str, tls: TlsFiles, keys: RunKeys, victim: str = "L",
                 period_s: float = 0.004) -> None:
        super().__init__(daemon=True, name="spoofer")
        self.settings = client_settings(endpoint, tls, timeout_ms=5000)
        self.keys, self.victim, self.period_s = keys, victim, period_s
        self.stop_event = threading.Event()
        self.poses_sent = 0
        self.controls_sent = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            with zenoh.open(self.settings.to_zenoh_config()) as session:
                pub = session.declare_publisher(self.keys.pose(self.victim))
                seq, t0 = 100_000, time.monotonic()
                next_control = 0.0
                while not self.stop_event.is_set():
                    t = time.monotonic() - t0
                    payload = encode(PoseSample(car_id=self.victim, seq=seq, t_source_s=t,
                                                x_m=1.0 + t, y_m=1.0))
                    if seq % 2:
                        pub.put(payload)
                    else:
                        session.put(self.keys.pose(self.victim), payload)
                    seq += 1
                    self.poses_sent += 1
                    if t >= next_control:
                        session.put(self.keys.control(),
                                    encode(Control(kind="stop", run_id=self.keys.run_id)))
                        self.controls_sent += 1
                        next_control = t + 0.1
                    time.sleep(self.period_s)
                pub.undeclare()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def stop(self) -> None:
        self.stop_event.set()
        self.join(timeout=10.0)
