"""The secure profile of a run: PKI files to session settings, the router's access control, and
the launcher's own mTLS router.

- ``formation pki init DIR --scenario FILE [--san NAME ...]`` (`cli_pki`): a CA and one
  certificate per identity (`formation.pki`).
- ``--pki DIR`` (or ``FORMATION_PKI=DIR``) on ``formation car``, ``record`` and ``router``: the
  process presents ``DIR/<identity>.crt`` (identity: the car id, ``recorder``, ``router``), trusts
  ``DIR/ca.crt`` only, and talks ``tls/`` as a client of the router (`bus_settings`).
- ``formation run --secure [--pki DIR]``: the launcher creates a fresh PKI in ``<run>/pki/``
  (unless ``--pki``), starts ``formation router --pki`` as its own process listening on
  ``tls/127.0.0.1:<ephemeral>`` with the run's access control and its denial log in
  ``<run>/log/router.log``, and joins it as the client ``launcher`` (`SecureBus`); cars and
  recorder are clients of that router.

Why no signed payloads: every rule the issue asks for is one Zenoh's router enforces on its own
(mTLS identities, put / subscribe / liveliness-token rules by certificate CN, default deny), and
in this profile every message passes that router: clients only, no peer links, no multicast. A
signature would add a check the router already made. It would be needed only if samples could
reach a car without passing the router, which this profile refuses (`bus.config`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

import zenoh

from bus.acl import access_control
from bus.closing import Closing
from bus.config import ENV_PKI, BusSettings, TlsFiles, resolve_settings, split_endpoints
from bus.session import close_quietly
from formation import pki as pkimod

SECURE_LISTEN = "tls/127.0.0.1:0"
ROUTER_READY_TIMEOUT_S = 20.0


def tls_files(pki_dir: Path | str, name: str) -> TlsFiles:
    """The TLS files of identity `name` in `pki_dir`; ValueError naming what is missing."""
    missing = pkimod.missing_files(pki_dir, [name])
    if missing:
        raise ValueError(
            f"--pki {pki_dir}: no {', '.join(p.name for p in missing)} for identity {name!r} "
            f"(create them with: formation pki init {pki_dir} --scenario FILE)"
        )
    ident = pkimod.identity(pki_dir, name)
    return TlsFiles(root_ca_certificate=str(pkimod.ca_certificate(pki_dir).resolve()),
                    certificate=str(ident.certificate.resolve()),
                    private_key=str(ident.private_key.resolve()))


def pki_dir_from(flag: str | None, environ: dict[str, str] | None = None) -> str | None:
    """``--pki`` if given, else ``FORMATION_PKI`` (flags win), else None."""
    env = os.environ if environ is None else environ
    if flag:
        return flag
    value = env.get(ENV_PKI, "").strip()
    return value or None


def bus_settings(
    base: BusSettings, identity: str, *, connect: list[str] | None = None,
    mode: str | None = None, pki: str | None = None,
    environ: dict[str, str] | None = None,
) -> BusSettings:
    """A process's settings: defaults < scenario [bus] < environment < flags (`bus.config`).

    Parameters
    ----------
    identity : the certificate name this process presents in the secure profile.
    connect : ``--connect`` values (each may be a comma-separated list).
    mode, pki : ``--mode`` and ``--pki`` (``FORMATION_PKI`` when `pki` is None).
    """
    endpoints = [e for c in connect or [] for e in split_endpoints(c, "--connect")]
    directory = pki_dir_from(pki, environ)
    tls = tls_files(directory, identity) if directory else None
    return resolve_settings(base, environ, mode=mode, connect=endpoints or None, tls=tls)


def router_access_control(scenario: Any) -> dict[str, Any]:
    """The run's access-control block from the scenario's follow graph (`bus.acl`)."""
    from formation.car_process import LAUNCHER_ID
    from formation.recorder import RECORDER_ID

    follows = {c: scenario.car(c).follows for c in scenario.car_ids}
    pkimod.check_identity_names(follows)
    return access_control(follows, recorder=pkimod.RECORDER, launcher=pkimod.LAUNCHER,
                          recorder_token=RECORDER_ID, launcher_token=LAUNCHER_ID)


def secure_router_settings(listen: list[str], pki_dir: str, scenario: Any) -> BusSettings:
    """The router's settings: mTLS on `listen`, the run's access control, admin space on."""
    return BusSettings(mode="router", listen=list(listen), adminspace=True, gossip=False,
                       tls=tls_files(pki_dir, pkimod.ROUTER),
                       access_control=router_access_control(scenario))


def cli_pki(args: argparse.Namespace) -> int:
    """``formation pki init DIR --scenario FILE [--san NAME ...] [--days N]``."""
    from formation.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(exc, file=sys.stderr)
        return 2
    try:
        made = pkimod.init_pki(args.dir, scenario.car_ids, sans=args.san or [],
                               days=int(args.days))
    except (ValueError, OSError) as exc:
        print(f"formation pki init: {exc}", file=sys.stderr)
        return 2
    print(f"{args.dir}: CA and {len(made)} identities: {', '.join(i.name for i in made)}")
    return 0


class SecureBus(Closing):
    """The launcher's secure bus: a ``formation router --pki`` child and a ``launcher`` client.

    Parameters
    ----------
    scenario_path : the scenario file (the router derives its access control from it).
    scenario : the loaded scenario.
    pki_dir : where the PKI is; created fresh if it holds none.
    log_dir : the router's output goes to ``log_dir/router.log``.
    """

    def __init__(self, scenario_path: Path, scenario: Any, pki_dir: Path, log_dir: Path) -> None:
        self.scenario_path = scenario_path
        self.scenario = scenario
        self.pki_dir = pki_dir
        self.log_path = log_dir / "router.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.session: zenoh.Session | None = None
        self.endpoint = ""
        self._log: IO[bytes] | None = None

    def __enter__(self) -> zenoh.Session:
        try:
            return self._start()
        except BaseException:
            self.close()
            raise

    @property
    def child_env(self) -> dict[str, str]:
        """What the launcher's children need: the PKI (their identities are their names)."""
        return {ENV_PKI: str(self.pki_dir)}

    def _start(self) -> zenoh.Session:
        from formation.router import READY_PREFIX

        if not pkimod.ca_certificate(self.pki_dir).exists():
            pkimod.init_pki(self.pki_dir, self.scenario.car_ids)
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "formation", "router", "--listen", SECURE_LISTEN,
             "--pki", str(self.pki_dir), "--scenario", str(self.scenario_path)],
            stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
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
