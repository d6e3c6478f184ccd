"""``formation run --secure`` attacked while it runs: nothing gets through, the follower is unmoved.

During the run two attackers work on the run's own router (its endpoint and run id read from
the launcher's output, as an attacker on the host could find them):

- without a certificate: client sessions over plain ``tcp/`` and over ``tls/`` without a client
  certificate, tried again and again; every one must be refused;
- with F1's certificate and key (an insider; taken from ``<run>/pki``):
  `tests.helpers.secure.Spoofer`
  publishes well-formed pose samples in L's name every 4 ms (next sequence numbers, plausible
  times, 1 m off) and a ``stop`` control message every 0.1 s.

What must hold: the run ends normally at its full duration (a ``stop`` that got through would
end it early), F1's link from L shows no rejected sample (not one spoofed sample even reached
F1's validation) and no more samples than L published, the router's log names the refused
F1 puts, and F1's error stays what the harness predicts:

- short run (default suite, 10 s): F1's RMS over [eps, end] below the harness value + 15 % (the
  e2e launcher tests' bound, ``tests/test_e2e_launcher.py``); one spoofed sample 1 m off moves
  the delayed reference by metres;
- full paper run (slow): F1's RMS over the last 10 s <= 5e-5 m (the issue's figure; the
  distributed paper run measures 5.1e-5 m unattacked on this machine, README "Benchmarks").
"""

from __future__ import annotations

import json
import re
import threading
from pathlib import Path

import pytest
import zenoh

from bus.config import BusSettings
from bus.keys import RunKeys
from bus.session import close_quietly
from formation.rundir.directory import read_json
from formation.secure.profile import tls_files
from tests.helpers.e2e import (
    SCENARIOS,
    alive_children,
    harness_errors,
    launch,
    run_errors,
    stop_all,
    wait_exit,
    wait_running,
)
from tests.helpers.secure import Spoofer, try_join

pytestmark = pytest.mark.integration

PAPER = SCENARIOS / "paper.toml"
RMS_REL_TOL = 0.15
START_TIMEOUT_S = 60.0


class Gatecrasher(threading.Thread):
    """Tries to join without a certificate (tcp, then tls without a client certificate) in a
    loop; counts attempts and joins."""

    def __init__(self, endpoint: str, ca: Path) -> None:
        super().__init__(daemon=True, name="gatecrasher")
        self.endpoint, self.ca = endpoint, ca
        self.attempts = 0
        self.joined: list[str] = []
        self.stop_event = threading.Event()

    def run(self) -> None:
        while not self.stop_event.is_set():
            if try_join(self.endpoint.replace("tls/", "tcp/"), None, timeout_ms=500) is None:
                self.joined.append("tcp")
            cfg = BusSettings(mode="client", connect=[self.endpoint],
                              connect_timeout_ms=500).to_json()
            cfg["transport"]["link"]["tls"] = {"root_ca_certificate": str(self.ca)}
            try:
                s = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
            except Exception:  # noqa: BLE001 - refused, as it must be
                pass
            else:
                self.joined.append("tls without certificate")
                close_quietly(s)
            self.attempts += 2
            self.stop_event.wait(0.2)

    def stop(self) -> None:
        self.stop_event.set()
        self.join(timeout=10.0)


def _attacked_run(tmp_path: Path, duration_s: float) -> tuple[Path, Spoofer, Gatecrasher]:
    out = tmp_path / "secure-run"
    run = launch(PAPER, out, "--secure", "--duration", repr(duration_s))
    spoofer = gate = None
    try:
        wait_running(run, ["L", "F1"], 0.5, START_TIMEOUT_S)
        text = run.stdout()
        run_id = re.search(r"^run (\S+):", text, re.M).group(1)  # type: ignore[union-attr]
        endpoint = re.search(r"(tls/127\.0\.0\.1:\d+)", text).group(1)  # type: ignore[union-attr]
        spoofer = Spoofer(endpoint, tls_files(out / "pki", "F1"), RunKeys(run_id))
        gate = Gatecrasher(endpoint, out / "pki" / "ca.crt")
        spoofer.start()
        gate.start()
        rc = wait_exit(run, duration_s + 120.0)
        assert rc == 0, f"{run.stdout()[-3000:]}\n{run.stderr()[-3000:]}"
    finally:
        for t in (spoofer, gate):
            if t is not None:
                t.stop()
        stop_all(run)
    assert spoofer.error is None, spoofer.error
    assert spoofer.poses_sent > 100 and spoofer.controls_sent > 5
    assert gate.attempts >= 4 and gate.joined == []
    assert not alive_children(run.pids() or {})
    return out, spoofer, gate


def _assert_nothing_got_through(out: Path, duration_s: float) -> dict:
    metrics = read_json(out / "metrics.json")
    link = metrics["links"]["L->F1"]
    assert link["rejected_total"] == 0, link  # no spoofed sample even reached F1's validation
    published = (duration_s + 1.0) * 100 * 1.05  # L's 100 Hz over pre-roll + run, generous
    assert link["samples"] <= published, link
    for car in ("L", "F1"):  # ran to the end: no spoofed stop got through
        assert metrics["cars"][car]["t_end_s"] >= duration_s - 0.05, metrics["cars"][car]
    log = (out / "log" / "router.log").read_text()
    assert re.search(r"ACL denied CN=F1 (may not )?Put \(ingress\) on \S+/car/L/pose", log), \
        log[-2000:]
    return metrics


@pytest.mark.slow
def test_a_short_secure_run_under_attack_is_unmoved(tmp_path: Path) -> None:
    duration = 10.0
    out, spoofer, gate = _attacked_run(tmp_path, duration)
    _assert_nothing_got_through(out, duration)
    end = duration - 1e-3
    dist = run_errors(out, end, 2.0)
    harness, _ = harness_errors(PAPER, duration, 2.0)
    print(f"\nF1 RMS [eps, end]: attacked secure run {dist['F1'].rms_eps_m:.6g} m, harness "
          f"{harness['F1'].rms_eps_m:.6g} m; spoofed poses {spoofer.poses_sent}, stops "
          f"{spoofer.controls_sent}, join attempts without certificate {gate.attempts}")
    assert dist["F1"].rms_eps_m <= harness["F1"].rms_eps_m * (1 + RMS_REL_TOL)


@pytest.mark.slow
def test_the_full_paper_run_secure_and_attacked_keeps_the_follower_error(tmp_path: Path) -> None:
    duration = 40.0
    out, spoofer, gate = _attacked_run(tmp_path, duration)
    metrics = _assert_nothing_got_through(out, duration)
    rms_last10 = metrics["cars"]["F1"]["rms_error_last10s_m"]
    print(f"\nF1 RMS last 10 s {rms_last10:.3g} m; spoofed poses {spoofer.poses_sent}, stops "
          f"{spoofer.controls_sent}, join attempts without certificate {gate.attempts}; "
          f"link {metrics['links']['L->F1']}")
    assert rms_last10 <= 5e-5
