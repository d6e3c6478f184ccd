"""The secure profile of a run: PKI files to session settings, the router's access control, and
the launcher's own mTLS router.

- ``formation pki init DIR --scenario FILE [--san NAME ...]`` (`cli_pki`): a CA and one
  certificate per identity (`formation.secure.pki`).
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

from pathlib import Path
from typing import Any

from bus.acl import access_control
from bus.config import BusSettings, TlsFiles, split_endpoints
from bus.keys import LAUNCHER_ID, RECORDER_ID
from formation.secure import layout
from formation.settings import Settings


def tls_files(pki_dir: Path | str, name: str) -> TlsFiles:
    """The TLS files of identity `name` in `pki_dir`; ValueError naming what is missing."""
    missing = layout.missing_files(pki_dir, [name])
    if missing:
        raise ValueError(
            f"--pki {pki_dir}: no {', '.join(p.name for p in missing)} for identity {name!r} "
            f"(create them with: formation pki init {pki_dir} --scenario FILE)"
        )
    ident = layout.identity(pki_dir, name)
    return TlsFiles(root_ca_certificate=str(layout.ca_certificate(pki_dir).resolve()),
                    certificate=str(ident.certificate.resolve()),
                    private_key=str(ident.private_key.resolve()))


def pki_dir_from(flag: str | None, settings: Settings) -> str | None:
    """``--pki`` if given, else ``FORMATION_PKI`` (flags win), else None."""
    if flag:
        return flag
    return None if settings.pki is None else str(settings.pki)


def bus_settings(
    base: BusSettings, identity: str, settings: Settings, *, connect: list[str] | None = None,
    mode: str | None = None, pki: str | None = None,
) -> BusSettings:
    """A process's session: defaults < scenario [bus] < environment < flags
    (`formation.settings`).

    Parameters
    ----------
    identity : the certificate name this process presents in the secure profile.
    settings : the process's settings (its environment).
    connect : ``--connect`` values (each may be a comma-separated list).
    mode, pki : ``--mode`` and ``--pki`` (``FORMATION_PKI`` when `pki` is None).
    """
    endpoints = [e for c in connect or [] for e in split_endpoints(c, "--connect")]
    directory = pki_dir_from(pki, settings)
    tls = tls_files(directory, identity) if directory else None
    return settings.bus_settings(base, mode=mode, connect=endpoints or None, tls=tls)


def router_access_control(scenario: Any) -> dict[str, Any]:
    """The run's access-control block from the scenario's follow graph (`bus.acl`)."""
    follows = {c: scenario.car(c).follows for c in scenario.car_ids}
    layout.check_identity_names(follows)
    return access_control(follows, recorder=layout.RECORDER, launcher=layout.LAUNCHER,
                          recorder_token=RECORDER_ID, launcher_token=LAUNCHER_ID)


def secure_router_settings(listen: list[str], pki_dir: str, scenario: Any) -> BusSettings:
    """The router's settings: mTLS on `listen`, the run's access control, admin space on."""
    return BusSettings(mode="router", listen=list(listen), adminspace=True, gossip=False,
                       tls=tls_files(pki_dir, layout.ROUTER),
                       access_control=router_access_control(scenario))


