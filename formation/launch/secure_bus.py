"""The launcher's secure bus: a ``formation router --pki`` child process and a ``launcher``
client session (the secure profile, `formation.secure.profile`)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

import zenoh

from bus.config import BusSettings
from bus.session import close_quietly
from formation.process.router import READY_PREFIX
from formation.secure import pki as pkimod
from formation.secure.profile import tls_files
from formation.settings import Settings

SECURE_LISTEN = "tls/127.0.0.1:0"
ROUTER_READY_TIMEOUT_S = 20.0


class SecureBus:
    """The launcher's secure bus: a ``formation router --pki`` child and a ``launcher`` client.

    Parameters
    ----------
    scenario_path : the scenario file (the router derives its access control from it).
    scenario : the loaded scenario.
    pki_dir : where the PKI is; created fresh if it holds none.
    log_dir : the router's output goes to ``log_dir/router.log``.
    settings : the launcher's settings; the router process is started with them.
    """

    def __init__(self, scenario_path: Path, scenario: Any, pki_dir: Path, log_dir: Path,
                 settings: Settings) -> None:
        self.settings = settings
        self.scenario_path = scenario_path
        self.scenario = scenario
        self.pki_dir = pki_dir
        self.log_path = log_dir / "router.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.session: zenoh.Session | None = None
        self.endpoint = ""
        self._log: IO[bytes] | None = None

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __enter__(self) -> zenoh.Session:
        try:
            return self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> zenoh.Session:
        if not pkimod.ca_certificate(self.pki_dir).exists():
            pkimod.init_pki(self.pki_dir, self.scenario.car_ids)
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "formation", "router", "--listen", SECURE_LISTEN,
             "--pki", str(self.pki_dir), "--scenario", str(self.scenario_path)],
            stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
            start_new_session=True,
            env={**self.settings.child_environ(), "PYTHONUNBUFFERED": "1"},
        )
        deadline = time.monotonic() + ROUTER_READY_TIMEOUT_S
        while not self.endpoint:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the secure router did not start (see {self.log_path})")
            for line in self.log_path.read_text(errors="replace").splitlines():
                if line.startswith(READY_PREFIX):
                    self.endpoint = line[len(READY_PREFIX):].strip()
                    break
            time.sleep(0.05)
        settings = BusSettings(mode="client", connect=[self.endpoint],
                               tls=tls_files(self.pki_dir, pkimod.LAUNCHER))
        self.session = zenoh.open(settings.to_zenoh_config())
        return self.session

    def close(self) -> None:
        """Close the launcher's session, then end the router (SIGTERM, SIGKILL after 5 s)."""
        if self.session is not None:
            close_quietly(self.session)
            self.session = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        if self._log is not None:
            self._log.close()
            self._log = None
