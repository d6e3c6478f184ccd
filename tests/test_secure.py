"""The secure profile: PKI, access control by certificate, and attacks on a real mTLS router.

The router is a real ``formation router --pki`` process on ``tls/127.0.0.1:<ephemeral>``; the
clients are real Zenoh sessions in this process. Every refusal test has its positive control in
the same router (a valid certificate joins and its samples arrive), so a test cannot pass because
the setup is broken.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import stat
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from bus.acl import access_control
from bus.config import BusSettings, TlsFiles
from bus.keys import AnyRunKeys, RunKeys
from bus.session import close_quietly
from formation.cli import app as cli
from formation.secure.pki import CertificateAuthority, init_pki
from formation.secure.profile import tls_files
from tests.helpers.secure import (
    Spoofer,
    client_settings,
    start_router,
    stop_process,
    try_join,
)

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
DENIED = "formation router: ACL denied"


# ------------------------------------------------------------------------------- PKI
def test_pki_init_writes_one_private_identity_per_process(tmp_path: Path) -> None:
    pki = tmp_path / "pki"
    assert cli.main(["pki", "init", str(pki), "--scenario", str(PAPER),
                     "--san", "10.211.0.1", "--san", "router"]) == 0
    ca = x509.load_pem_x509_certificate((pki / "ca.crt").read_bytes())
    for name in ("L", "F1", "recorder", "launcher", "router"):
        cert = x509.load_pem_x509_certificate((pki / f"{name}.crt").read_bytes())
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == name
        cert.verify_directly_issued_by(ca)
        assert stat.S_IMODE(os.stat(pki / f"{name}.key").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(pki / "ca.key").st_mode) == 0o600
    router = x509.load_pem_x509_certificate((pki / "router.crt").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1",
                                                                            "10.211.0.1"}
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "router"}
    # never overwritten; bad SANs and reserved car names are refused before anything is written
    assert cli.main(["pki", "init", str(pki), "--scenario", str(PAPER)]) == 2
    assert cli.main(["pki", "init", str(tmp_path / "x"), "--scenario", str(PAPER),
                     "--san", "bad host!"]) == 2
    with pytest.raises(ValueError, match="reserved"):
        init_pki(tmp_path / "y", ["L", "recorder"])
    assert not (tmp_path / "y").exists()


def test_access_control_follows_the_graph_and_the_key_names() -> None:
    acl = access_control({"L": None, "F1": "L", "F2": "F1"})
    k = AnyRunKeys()
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    by_subject = {p["subjects"][0]: [rules[r] for r in p["rules"]] for p in acl["policies"]}

    def keys(subject: str, flow: str, message: str) -> set[str]:
        return {key for r in by_subject[subject] if flow in r["flows"]
                and message in r["messages"] for key in r["key_exprs"]}

    for car, pred in (("L", None), ("F1", "L"), ("F2", "F1")):
        sid = f"car-{car}"
        assert keys(sid, "ingress", "put") == {k.pose(car), k.horizon(car), k.status(car),
                                               k.telemetry(car)}
        assert keys(sid, "ingress", "liveliness_token") == {k.liveliness(car)}
        expect = {k.control(), k.receipt(car)} | (
            {k.pose(pred), k.horizon(pred)} if pred else set())
        assert keys(sid, "ingress", "declare_subscriber") == expect
        assert keys(sid, "egress", "put") == expect
    assert keys("recorder", "ingress", "declare_subscriber") == {k.telemetry_all(),
                                                                 k.status_all()}
    putters = {s for s in by_subject if k.control() in keys(s, "ingress", "put")}
    assert putters == {"launcher", "recorder"}  # the recorder conducts the start
    assert {s for s in by_subject if keys(s, "ingress", "put") & {k.receipt_all()}} == {
        "recorder"}  # only the recorder confirms telemetry
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects["car-F1"] == ["F1"] and subjects["launcher"] == ["launcher"]
    with pytest.raises(ValueError, match="not a car"):
        access_control({"F1": "L"})
    with pytest.raises(ValueError, match="own name"):
        access_control({"recorder": None})


# ------------------------------------------------------------------------------- router
@pytest.fixture(scope="module")
def secure_router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str, Path]]:
    """(pki, endpoint, router log) of one secure router process for the module."""
    base = tmp_path_factory.mktemp("secure")
    pki = base / "pki"
    init_pki(pki, ["L", "F1"])
    log = base / "router.log"
    proc, endpoint = start_router(pki, PAPER, log)
    try:
        yield pki, endpoint, log
    finally:
        stop_process(proc)


class Inbox:
    """Collects the payloads a subscription receives (on Zenoh's thread, appended only)."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append(sample.payload.to_bytes())

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)


def _open(endpoint: str, tls: TlsFiles | None) -> zenoh.Session:
    return zenoh.open(client_settings(endpoint, tls, timeout_ms=5000).to_zenoh_config())


def _wait(cond: object, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.02)
    return bool(cond())  # type: ignore[operator]


@pytest.mark.integration
def test_the_router_drops_puts_in_another_cars_name_and_on_control(
    secure_router: tuple[Path, str, Path],
) -> None:
    pki, endpoint, log = secure_router
    keys = RunKeys("acl-test")
    leader = _open(endpoint, tls_files(pki, "L"))
    follower = _open(endpoint, tls_files(pki, "F1"))
    spoofer = _open(endpoint, tls_files(pki, "F1"))  # an insider holding F1's key
    launcher = _open(endpoint, tls_files(pki, "launcher"))
    try:
        poses, controls = Inbox(), Inbox()
        subs = [follower.declare_subscriber(keys.pose("L"), poses),
                follower.declare_subscriber(keys.control(), controls)]
        time.sleep(0.5)  # the subscriptions propagate
        # positive controls: the leader's poses and the launcher's control reach the follower
        for i in range(30):
            leader.put(keys.pose("L"), b"L%d" % i)
        launcher.put(keys.control(), b"from the launcher")
        assert _wait(lambda: len(poses) == 30 and len(controls) == 1), (len(poses),
                                                                        len(controls))
        # the attack: plain puts and a declared publisher, in L's name and on control
        pub = spoofer.declare_publisher(keys.pose("L"))
        time.sleep(0.2)
        for i in range(200):
            spoofer.put(keys.pose("L"), b"spoof%d" % i)
            pub.put(b"spoof-pub%d" % i)
        for _ in range(20):
            spoofer.put(keys.control(), b"stop")
        leader.put(keys.pose("L"), b"after")  # a marker: everything before it was routed
        assert _wait(lambda: len(poses) == 31)
        time.sleep(0.3)
        assert poses.items[-1] == b"after"
        assert not [p for p in poses.items if p.startswith(b"spoof")]
        assert controls.items == [b"from the launcher"]
        for s in subs:
            s.undeclare()
        pub.undeclare()
    finally:
        for s in (spoofer, launcher, leader, follower):
            close_quietly(s)
    # the denial is visible in the router's log, with the certificate's name and the key
    for key in (keys.pose("L"), keys.control()):
        line = re.compile(rf"{DENIED} CN=F1 (may not )?Put \(ingress\) on {re.escape(key)}\b")
        assert _wait(lambda line=line: line.search(log.read_text()) is not None), \
            log.read_text()[-3000:]


def _no_client_certificate(endpoint: str, pki: Path) -> str | None:
    """A tls/ client that trusts the CA but presents no certificate: the error or None."""
    cfg = BusSettings(mode="client", connect=[endpoint], connect_timeout_ms=1500).to_json()
    cfg["transport"]["link"]["tls"] = {"root_ca_certificate": str(pki / "ca.crt")}
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
    except Exception as exc:  # noqa: BLE001 - the refusal is the expected outcome
        return str(exc)
    close_quietly(session)
    return None


@pytest.mark.integration
def test_no_certificate_another_ca_or_an_expired_certificate_cannot_join(
    secure_router: tuple[Path, str, Path], tmp_path: Path,
) -> None:
    pki, endpoint, _ = secure_router
    assert try_join(endpoint, tls_files(pki, "F1")) is None  # the positive control
    assert try_join(endpoint.replace("tls/", "tcp/"), None) is not None  # plain tcp
    assert _no_client_certificate(endpoint, pki) is not None
    other = tmp_path / "other"
    init_pki(other, ["F1"])  # another CA, same names
    assert try_join(endpoint, tls_files(other, "F1")) is not None
    assert try_join(endpoint, TlsFiles(root_ca_certificate=str(pki / "ca.crt"),
                                       certificate=str(other / "F1.crt"),
                                       private_key=str(other / "F1.key"))) is not None
    expired = tmp_path / "expired"
    now = dt.datetime.now(dt.UTC)
    CertificateAuthority.load(pki).issue(expired, "F1", not_before=now - dt.timedelta(days=10),
                                         not_after=now - dt.timedelta(days=1))
    assert try_join(endpoint, TlsFiles(root_ca_certificate=str(pki / "ca.crt"),
                                       certificate=str(expired / "F1.crt"),
                                       private_key=str(expired / "F1.key"))) is not None


def test_the_secure_profile_refuses_what_would_bypass_the_router(tmp_path: Path) -> None:
    init_pki(tmp_path, ["L"])
    tls = tls_files(tmp_path, "L")
    with pytest.raises(ValueError, match="tls/"):
        BusSettings(mode="client", connect=["tcp/127.0.0.1:7447"], tls=tls)
    with pytest.raises(ValueError, match="peer"):
        BusSettings(mode="peer", connect=["tls/127.0.0.1:7447"], tls=tls)
    with pytest.raises(ValueError, match="multicast"):
        BusSettings(mode="client", connect=["tls/127.0.0.1:7447"], tls=tls,
                    multicast_scouting=True)
    with pytest.raises(ValueError, match="router"):
        BusSettings(mode="client", connect=["tls/127.0.0.1:7447"], access_control={})
    with pytest.raises(ValueError, match="formation pki init"):
        tls_files(tmp_path, "F9")


@pytest.mark.integration
def test_the_router_refuses_a_scenario_with_a_reserved_car_name(tmp_path: Path) -> None:
    scenario = tmp_path / "bad.toml"
    scenario.write_text(PAPER.read_text().replace('"F1"', '"recorder"'))
    init_pki(tmp_path / "pki", ["L"])
    r = subprocess.run([*cli_cmd(), "router", "--listen", "tls/127.0.0.1:0", "--pki",
                        str(tmp_path / "pki"), "--scenario", str(scenario)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "reserved" in r.stderr


def cli_cmd() -> list[str]:
    import sys

    return [sys.executable, "-m", "formation"]


@pytest.mark.integration
def test_a_spoofer_thread_gets_nothing_through(secure_router: tuple[Path, str, Path]) -> None:
    """The `Spoofer` used by the attacked runs, against a subscriber: none of its samples."""
    pki, endpoint, _ = secure_router
    keys = RunKeys("spoof-thread")
    follower = _open(endpoint, tls_files(pki, "F1"))
    try:
        poses, controls = Inbox(), Inbox()
        subs = [follower.declare_subscriber(keys.pose("L"), poses),
                follower.declare_subscriber(keys.control(), controls)]
        time.sleep(0.3)
        spoofer = Spoofer(endpoint, tls_files(pki, "F1"), keys)
        spoofer.start()
        time.sleep(1.0)
        spoofer.stop()
        assert spoofer.error is None and spoofer.poses_sent > 50 and spoofer.controls_sent > 3
        time.sleep(0.2)
        assert len(poses) == 0 and len(controls) == 0
        for s in subs:
            s.undeclare()
    finally:
        close_quietly(follower)
