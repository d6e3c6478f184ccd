"""A car process on a real bus shrugs off hostile and foreign control traffic: garbage bytes,
truncated msgpack, a start for another run, a start whose epoch is absurdly far ahead. It keeps
waiting (reporting so), and a SIGTERM still ends it at once with exit code 0."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import msgpack
import pytest

from bus.keys import RunKeys
from bus.liveliness import LivelinessWatcher
from bus.messages import Control, encode
from bus.session import EmbeddedRouter
from formation.process.telemetry import CarReport, decode_report
from tests.helpers.e2e import PYTHON, ROOT, SCENARIOS, wait_for

pytestmark = pytest.mark.integration


def test_hostile_control_messages_do_not_start_or_crash_a_car(tmp_path) -> None:
    run_id = "hostile-control"
    keys = RunKeys(run_id)
    log_path = tmp_path / "car.log"
    with EmbeddedRouter() as router:
        session = router.session
        watcher = LivelinessWatcher(session, keys)
        reports: list[CarReport] = []
        status = session.declare_subscriber(
            keys.status("L"),
            lambda s: reports.append(r) if isinstance(r := decode_report(s.payload.to_bytes()),
                                                      CarReport) else None,
        )
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(
                [str(PYTHON), "-m", "formation", "car", "--scenario",
                 str(SCENARIOS / "paper.toml"), "--car", "L", "--run-id", run_id,
                 "--connect", router.endpoint],
                cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                env={**os.environ, "FORMATION_ZENOH_MODE": "peer"}, start_new_session=True,
            )
        try:
            assert watcher.wait_for(["L"], timeout_s=20.0), "the car never became alive"
            hostile = [
                os.urandom(64),
                msgpack.packb(["C", 1, "start", run_id, time.time() + 1.0])[:-3],  # truncated
                msgpack.packb({"kind": "start"}),  # wrong shape
                encode(Control(kind="start", run_id="another-run", epoch_unix_s=time.time() + 2)),
                encode(Control(kind="start", run_id=run_id, epoch_unix_s=time.time() + 1e6)),
                b"",
            ]
            for _ in range(3):
                for payload in hostile:
                    session.put(keys.control(), payload)
                time.sleep(0.1)
            t_sent = time.monotonic()
            # Still waiting, still reporting so, still alive, well after the traffic.
            wait_for(lambda: any(r.state == "waiting" for r in reports[-3:])
                     and time.monotonic() - t_sent > 1.0, 10.0, "waiting reports after the traffic")
            assert proc.poll() is None, log_path.read_text()
            assert all(r.state == "waiting" for r in reports), {r.state for r in reports}
            t0 = time.monotonic()
            os.killpg(proc.pid, signal.SIGTERM)
            assert proc.wait(timeout=5.0) == 0, log_path.read_text()
            print(f"\ncar exited 0 {time.monotonic() - t0:.2f} s after SIGTERM")
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5.0)
            status.undeclare()
            watcher.close()
    text = log_path.read_text()
    assert "ignored a start whose epoch is" in text, text
    assert "Traceback" not in text, text
