"""A car process started again after a ``restart`` fault: the car's state file and the rejoin.

Design. The plant of a car process is simulated inside it, so it dies with the process; a real
car's body would not. The body's state therefore lives outside the computer: a car with a
declared restart is started with ``--state-file PATH`` and writes its true plant state
(t, x, y, theta, v) at every control tick, before the tick's work, with one ``pwrite`` of 48
bytes (six little-endian doubles, the last a checksum; a SIGKILL cannot tear a write of one
page). That is the state at the start of the last tick: the car "stopped where its computer
died" (at most one control period before the kill; the body is taken to stop there).

The new process (``formation car ... --restart N --epoch E --state-file PATH``, started by the
launcher at ``until_s``): takes the run clock from the epoch (the start message is long gone),
reads the state, starts the car standing there at speed 0 (``agents.car.Car.restart_at``) on
the next control tick, and runs the ordinary real-time loop from there. It publishes with a new
incarnation (``bus.messages.new_incarnation``), so its followers accept its samples while the old
incarnation's history is set aside (``agents.delayed_reference``), and numbers its telemetry
chunks from ``N * RESTART_SEQ_BASE`` (the recorder counts gaps per process:
``chunk_gaps``). A follower rejoins through its catch-up from rest once its reference is
fresh (T after its first received sample); the leader at its first tick, through the same
catch-up onto its own reference p*(t) (``agents/leader.py`` ``start_at_rest``). The loop starts
at the first control tick after start-up (``run_realtime(first_tick=...)``), on time.

Why not the recorder's telemetry: rows leave a car in 0.1 s chunks, so the last 0.1-0.2 s before
a kill never reach it (20-40 cm at 2 m/s), and a car on another machine may not reach it at all.
"""

from __future__ import annotations

import logging
import math
import os
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.process.rt_loop import apply_car_scheduling, run_realtime


@dataclass(frozen=True, slots=True)
class RestartArgs:
    """``formation car --state-file PATH [--restart N --epoch E]`` (N = 0: the first process)."""

    state_file: str | None = None
    number: int = 0
    epoch_unix_s: float | None = None

    @classmethod
    def of(cls, args: Any) -> RestartArgs:
        """From the parsed command line; ValueError naming the flag when inconsistent."""
        n = int(getattr(args, "restart", None) or 0)
        path = getattr(args, "state_file", None)
        epoch = getattr(args, "epoch", None)
        if n < 0:
            raise ValueError(f"--restart: must be >= 0, got {n}")
        if n and (path is None or epoch is None or not math.isfinite(epoch)):
            raise ValueError("--restart: needs --state-file and a finite --epoch")
        return cls(path, n, epoch)


RESTART_SEQ_BASE = 1_000_000  # telemetry chunk seq of restart N starts at N * this
_FMT = struct.Struct("<6d")


class StateFile:
    """The car body's state, written every tick (module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o644)
        self._buf = bytearray(_FMT.size)  # packed in place every tick: no allocation per tick

    def write(self, t_s: float, state: Iterable[float]) -> None:
        """Store (t, x, y, theta, v) (s, m, m, rad, m/s)."""
        x, y, th, v = state
        _FMT.pack_into(self._buf, 0, t_s, x, y, th, v, t_s + x + y + th + v)
        os.pwrite(self._fd, self._buf, 0)

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def read_state(path: str | Path) -> tuple[float, float, float, float, float]:
    """(t, x, y, theta, v) from a state file; ValueError naming the file if missing or torn."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: no car state to restart from ({exc})") from exc
    if len(data) < _FMT.size:
        raise ValueError(f"{path}: car state file too short ({len(data)} bytes)")
    t, x, y, th, v, check = _FMT.unpack_from(data)
    vals = (t, x, y, th, v)
    if not all(map(math.isfinite, vals)) or abs(sum(vals) - check) > 1e-9 * (1 + abs(check)):
        raise ValueError(f"{path}: car state file corrupt")
    return vals


def chunk_gaps(seen: Iterable[int], announced: int | None) -> int:
    """Telemetry chunks missing from one table of one car, counted per process.

    `seen`: the chunk seqs received; `announced`: the count in the newest process's final
    report (seqs ``base .. announced - 1``, base = N * RESTART_SEQ_BASE), None without one.
    An earlier process (killed) is judged by the largest seq seen from it.
    """
    by_proc: dict[int, list[int]] = {}
    for s in seen:
        by_proc.setdefault(int(s) // RESTART_SEQ_BASE, []).append(int(s))
    last = None if announced is None else (int(announced) - 1) // RESTART_SEQ_BASE
    if announced is not None and int(announced) % RESTART_SEQ_BASE == 0:
        last = None  # a process that sent nothing announces its own base
    gaps = 0
    for n, seqs in by_proc.items():
        base = n * RESTART_SEQ_BASE
        expected = (int(announced) if announced is not None and n == last
                    else max(seqs) + 1) - base
        gaps += max(0, expected - len(set(seqs)))
    if announced is not None and last is not None and last not in by_proc:
        gaps += int(announced) - last * RESTART_SEQ_BASE
    return gaps


def run_restarted(proc: Any, clock: Any) -> None:
    """Run a restarted car process (``formation.process.car.CarProcess``) on `clock` (the run
    clock from ``--epoch``): the car standing where the old process died, the real-time loop
    from the next control tick (module docstring)."""

    r = proc.restart
    proc.epoch_unix_s = clock.epoch_unix_s
    t_died, x, y, th, _ = read_state(r.state_file)
    f = proc.sim.timing.control_rate_hz
    proc.warm_up_telemetry()
    apply_car_scheduling(proc)  # as a first start (pinning included)
    k0 = math.ceil(clock.now() * f)  # the next control tick: the loop starts there, on time
    t0 = k0 / f
    if not 0.0 <= t0 < proc.sim.timing.duration_s:
        raise ValueError(f"car {proc.car_id}: restart at t = {t0:.3f} s is outside the run")
    proc.car.restart_at(t0, x, y, th)
    logging.getLogger("formation.car").warning(
        "car %s: restart %d at t = %.3f s from (%.4f, %.4f, %.4f rad), the state at t = %.4f s",
        proc.car_id, r.number, t0, x, y, th, t_died)
    run_realtime(proc, clock, first_tick=k0)
