"""The leftover-process guard of tests/conftest.py sees a real formation process it must end."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import _formation_processes
from tests.helpers.e2e import ROOT


def test_the_guard_sees_a_formation_process_started_here_and_not_another_directorys(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "formation", "router", "--listen",
                             "tcp/127.0.0.1:0"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        assert proc.stdout is not None and "listening on" in proc.stdout.readline().decode()
        assert proc.pid in _formation_processes((ROOT,))
        assert proc.pid not in _formation_processes((tmp_path,))  # someone else's checkout
    finally:
        proc.kill()
        proc.wait()
    assert proc.pid not in _formation_processes((ROOT,))
