"""The secure profile's PKI directory: its file names and the identities of a run.

``DIR/ca.crt`` (and ``ca.key``), then ``DIR/<name>.crt`` and ``DIR/<name>.key`` per identity:
every car id, ``recorder``, ``launcher`` and ``router``. Creating the files is
``formation/secure/pki.py`` (cryptography); this module only names them, so a process that
reads its identity's files does not load the cryptography package.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from bus.keys import validate_id

ROUTER = "router"
RECORDER = "recorder"
LAUNCHER = "launcher"
RESERVED_NAMES = (ROUTER, RECORDER, LAUNCHER)
"""Identities that are not cars; a car may not be named like one of them."""
CA_NAME = "ca"


@dataclass(frozen=True)
class Identity:
    """Where one identity's files are: ``<dir>/<name>.crt`` and ``<dir>/<name>.key``."""

    name: str
    certificate: Path
    private_key: Path


def identity(pki_dir: Path | str, name: str) -> Identity:
    """The files of `name` in `pki_dir` (not checked for existence)."""
    d = Path(pki_dir)
    return Identity(name, d / f"{name}.crt", d / f"{name}.key")


def ca_certificate(pki_dir: Path | str) -> Path:
    """``<pki_dir>/ca.crt``."""
    return Path(pki_dir) / f"{CA_NAME}.crt"


def check_identity_names(cars: Iterable[str]) -> list[str]:
    """Every identity of a run: the cars, then recorder, launcher, router.

    Raises ValueError if a car id is not a valid id or collides with a reserved name.
    """
    names = []
    for car in cars:
        validate_id(car, "car id")
        if car in RESERVED_NAMES:
            raise ValueError(f"car id {car!r} is reserved in the secure profile (the "
                             f"identities {', '.join(RESERVED_NAMES)} are not cars); rename it")
        names.append(car)
    return [*names, RECORDER, LAUNCHER, ROUTER]


def missing_files(pki_dir: Path | str, names: Iterable[str]) -> list[Path]:
    """The files of ``ca.crt`` and of `names` that `pki_dir` lacks (empty: complete)."""
    paths = [ca_certificate(pki_dir)]
    for name in names:
        ident = identity(pki_dir, name)
        paths += [ident.certificate, ident.private_key]
    return [p for p in paths if not p.is_file()]
