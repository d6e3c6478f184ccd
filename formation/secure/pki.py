"""The secure profile's PKI: one CA, one key and certificate per process of a run.

``formation pki init DIR --scenario FILE`` writes::

    DIR/ca.crt            the run's certificate authority (self-signed, ECDSA P-256)
    DIR/ca.key            its private key (mode 0600; needed only to issue more certificates)
    DIR/<name>.crt        one per identity: every car id, ``recorder``, ``launcher``, ``router``
    DIR/<name>.key        its private key (mode 0600)

The certificate's common name (CN) is the identity: the router's access control names its
subjects by ``cert_common_names`` (`bus.acl`). The router's certificate carries the subject
alternative names the clients connect to (``127.0.0.1``, ``localhost`` and every ``--san``
given: the router host's IP addresses or DNS names), because the clients verify the router's
name (Zenoh's ``verify_name_on_connect`` stays on). Client certificates are for client
authentication only (extended key usage ``clientAuth``); the router's for both.

The directory's layout and the identity names are ``formation/secure/layout.py`` (no
cryptography: a process that only reads its files does not load it); they are re-exported here.

Keys are ECDSA P-256 in PKCS#8 PEM (rustls, inside Zenoh, reads them). Certificates are valid
from one minute before issue (clock skew between hosts) for ``days`` days.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bus.keys import validate_id
from formation.secure.layout import (
    CA_NAME,
    LAUNCHER,
    RECORDER,
    RESERVED_NAMES,
    ROUTER,
    Identity,
    ca_certificate,
    check_identity_names,
    identity,
    missing_files,
)

DEFAULT_DAYS = 90
DEFAULT_ROUTER_SANS = ("127.0.0.1", "localhost")
SKEW = dt.timedelta(minutes=1)
KEY_MODE = 0o600


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, KEY_MODE)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, KEY_MODE)  # whatever the umask


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _san(names: Sequence[str]) -> x509.SubjectAlternativeName:
    entries: list[x509.GeneralName] = []
    for name in names:
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            entries.append(x509.DNSName(name))
    return x509.SubjectAlternativeName(entries)


def validate_san(name: str) -> str:
    """An IP address or a DNS name for the router certificate; ValueError naming ``--san``."""
    text = name.strip()
    try:
        ipaddress.ip_address(text)
        return text
    except ValueError:
        pass
    labels = text.split(".")
    if not text or len(text) > 253 or not all(
        0 < len(lb) <= 63 and lb.replace("-", "").isalnum() and lb[0] != "-" and lb[-1] != "-"
        for lb in labels
    ):
        raise ValueError(f"--san: {name!r} is neither an IP address nor a DNS name")
    return text


class CertificateAuthority:
    """A CA key and certificate that issues the run's certificates."""

    def __init__(self, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
        self.key = key
        self.cert = cert

    @classmethod
    def create(cls, common_name: str = "formation run CA", days: int = DEFAULT_DAYS,
               now: dt.datetime | None = None) -> CertificateAuthority:
        """A fresh self-signed CA valid for `days` days from `now` (default: the current time)."""
        now = dt.datetime.now(dt.UTC) if now is None else now
        key = _new_key()
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
        cert = (
            x509.CertificateBuilder()
            .subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - SKEW).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256())
        )
        return cls(key, cert)

    @classmethod
    def load(cls, pki_dir: Path | str) -> CertificateAuthority:
        """Read ``ca.crt`` and ``ca.key`` from `pki_dir`."""
        d = Path(pki_dir)
        cert = x509.load_pem_x509_certificate((d / f"{CA_NAME}.crt").read_bytes())
        key = serialization.load_pem_private_key((d / f"{CA_NAME}.key").read_bytes(), None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{d / (CA_NAME + '.key')}: not an EC private key")
        return cls(key, cert)

    def save(self, pki_dir: Path | str) -> None:
        """Write ``ca.crt`` and ``ca.key`` (0600) into `pki_dir`."""
        d = Path(pki_dir)
        d.mkdir(parents=True, exist_ok=True)
        _write_cert(d / f"{CA_NAME}.crt", self.cert)
        _write_key(d / f"{CA_NAME}.key", self.key)

    def issue(
        self, pki_dir: Path | str, name: str, *, server_names: Sequence[str] = (),
        days: int = DEFAULT_DAYS, not_before: dt.datetime | None = None,
        not_after: dt.datetime | None = None,
    ) -> Identity:
        """Issue ``<pki_dir>/<name>.crt`` (CN = `name`) and its key.

        Parameters
        ----------
        server_names : subject alternative names (IP addresses or DNS names); given only for a
            router, whose certificate then also allows server authentication.
        days : validity from now; `not_before` / `not_after` override it (tests issue expired
            certificates this way).
        """
        validate_id(name, "identity name")
        now = dt.datetime.now(dt.UTC)
        start = now - SKEW if not_before is None else not_before
        end = now + dt.timedelta(days=days) if not_after is None else not_after
        key = _new_key()
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
        if server_names:
            usages.append(ExtendedKeyUsageOID.SERVER_AUTH)
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(self.cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=False,
                crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                self.key.public_key()), critical=False)
        )
        if server_names:
            builder = builder.add_extension(_san(server_names), critical=False)
        cert = builder.sign(self.key, hashes.SHA256())
        ident = identity(pki_dir, name)
        Path(pki_dir).mkdir(parents=True, exist_ok=True)
        _write_cert(ident.certificate, cert)
        _write_key(ident.private_key, key)
        return ident


def init_pki(
    pki_dir: Path | str, cars: Iterable[str], sans: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
) -> list[Identity]:
    """Create a CA and every identity of a run in `pki_dir`; return the identities.

    Parameters
    ----------
    cars : the scenario's car ids (each becomes a CN).
    sans : extra subject alternative names of the router (its IPs or DNS names on other hosts);
        ``127.0.0.1`` and ``localhost`` are always included.

    Raises ValueError on a reserved or invalid name, a bad SAN, or an existing CA in `pki_dir`
    (a PKI is never overwritten: remove the directory first).
    """
    d = Path(pki_dir)
    names = check_identity_names(cars)
    router_sans = list(dict.fromkeys([*DEFAULT_ROUTER_SANS, *(validate_san(s) for s in sans)]))
    if ca_certificate(d).exists():
        raise ValueError(f"{d}: already holds a PKI ({ca_certificate(d).name}); remove it or "
                         f"choose another directory")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    ca = CertificateAuthority.create(days=days)
    ca.save(d)
    out = []
    for name in names:
        server = router_sans if name == ROUTER else ()
        out.append(ca.issue(d, name, server_names=server, days=days))
    return out


__all__ = ["CA_NAME", "LAUNCHER", "RECORDER", "RESERVED_NAMES", "ROUTER", "CertificateAuthority",
           "Identity", "ca_certificate", "check_identity_names", "identity", "init_pki",
           "missing_files", "validate_san"]
