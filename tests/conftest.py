"""Shared test machinery: every integration test leaves no process of its own running.

The helpers themselves live in ``tests/helpers/`` (runs and processes, namespaces, the secure
router, compose services, bus peers, the outage harness, the linear observer model).
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers.e2e import ROOT

LEFTOVER_GRACE_S = 15.0  # a test's processes may take this long to end after it returned, s


def _formation_processes(roots: tuple[Path, ...]) -> dict[int, str]:
    """PID -> command line of every python process running formation code (``-m formation``
    or a tests/peers script) whose working directory is under one of `roots`."""
    out: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            cwd = Path(os.readlink(entry / "cwd"))
        except OSError:
            continue  # gone meanwhile, or not ours to read
        if "python" not in cmd or ("formation" not in cmd and "tests/peers" not in cmd):
            continue
        if any(cwd == r or r in cwd.parents for r in roots):
            out[int(entry.name)] = cmd.strip()
    return out


@pytest.fixture(autouse=True)
def no_process_left(request: pytest.FixtureRequest) -> Iterator[None]:
    """After an integration test: every formation process it started (in this checkout or its
    temporary directories) has ended within LEFTOVER_GRACE_S; any left is killed, by PID, and
    the test fails naming it."""
    if request.node.get_closest_marker("integration") is None:
        yield
        return
    roots = (ROOT, request.config._tmp_path_factory.getbasetemp())  # noqa: SLF001
    before = set(_formation_processes(roots))
    yield
    deadline = time.monotonic() + LEFTOVER_GRACE_S
    while True:
        left = {p: c for p, c in _formation_processes(roots).items() if p not in before}
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f"processes left running after the test (killed now): {left}"
