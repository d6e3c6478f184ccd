"""The exit codes of every ``formation`` command: one enum, one meaning per code.

Only this module numbers them; ``formation --help`` prints `describe`, and tests/test_docs.py
checks the README's table against `ExitCode` and `MEANINGS`.
"""

from __future__ import annotations

import enum
import signal


class ExitCode(enum.IntEnum):
    """What a ``formation`` process's exit status means."""

    OK = 0
    FAILED = 1
    INVALID = 2
    NOT_REALTIME = 3
    INCOMPLETE = 4
    NOT_RECOVERED = 5
    NOT_STARTED = 6
    JOINED_LATE = 7
    INTERRUPTED = 128 + signal.SIGINT
    TERMINATED = 128 + signal.SIGTERM


MEANINGS: dict[ExitCode, str] = {
    ExitCode.OK: "normal end",
    ExitCode.FAILED: "a car, the recorder or the command itself failed (see its log)",
    ExitCode.INVALID: "bad input (scenario, option, environment variable); nothing started",
    ExitCode.NOT_REALTIME: "with --strict-realtime: a car did not hold real time",
    ExitCode.INCOMPLETE: "every car finished, but some telemetry never reached the recorder",
    ExitCode.NOT_RECOVERED: "a car did not recover from a fault (lost link, pause, restart)",
    ExitCode.NOT_STARTED: "a process got no start in time (no start message, cars not ready)",
    ExitCode.JOINED_LATE: "a car process joined after run-clock t = 0",
    ExitCode.INTERRUPTED: "interrupted by SIGINT (Ctrl-C); what was recorded so far is kept",
    ExitCode.TERMINATED: "ended by SIGTERM; what was recorded so far is kept",
}


def interrupted_by(signum: int) -> ExitCode:
    """The exit code of a process ended by signal `signum` (SIGINT or SIGTERM)."""
    return ExitCode.INTERRUPTED if signum == signal.SIGINT else ExitCode.TERMINATED


def describe() -> str:
    """One line per code, for ``--help`` and the README."""
    return "\n".join(f"  {int(c):>3}  {MEANINGS[c]}" for c in ExitCode)


__all__ = ["MEANINGS", "ExitCode", "describe", "interrupted_by"]
