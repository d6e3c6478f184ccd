"""The launcher's side of ``[[faults]]`` (formation/scenario/faults.py): the run clock it
schedules by, and the signals it sends to the cars' process groups at the planned times."""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from bus.messages import Control
from bus.subscription import MessageSubscriber
from formation.scenario.faults import FAULTS_CSV, FaultSection, planned_rows, write_faults_csv


class FaultClock:
    """The run clock as the launcher sees it: ``time.time() - epoch`` (s), the epoch taken from
    the recorder's start message on the control key (NaN until one came). Exact to the wall
    clock's resolution, unlike the car reports (sent every 0.5 s, drained every 50 ms)."""

    def __init__(self, session: Any, control_key: str, run_id: str) -> None:
        self._sub = MessageSubscriber(session, control_key, Control, fifo_capacity=64)
        self._run_id = run_id
        self.epoch_unix_s = math.nan

    def now(self) -> float:
        """Run-clock seconds now (NaN before the start message)."""
        if not math.isfinite(self.epoch_unix_s):
            for msg in self._sub.drain():
                c = msg.message
                if c.run_id == self._run_id and c.kind == "start" and c.epoch_unix_s is not None:
                    self.epoch_unix_s = float(c.epoch_unix_s)
        return time.time() - self.epoch_unix_s

    def close(self) -> None:
        """Undeclare the subscription."""
        self._sub.close()


class FaultRunner:
    """Applies the process faults (kill, pause) of a run at run-clock times (launcher side).

    Parameters
    ----------
    faults : the scenario's faults.
    pids : car id -> PID of its process (the leader of its own process group).
    out_dir : the run directory (``faults.csv`` is rewritten after every action).

    Call :meth:`poll` with the current run-clock time (s) often (the launcher's 50 ms loop);
    :meth:`finish` sends a pending SIGCONT (never leave a process stopped) and writes the file.
    """

    def __init__(self, faults: Sequence[FaultSection], pids: Mapping[str, int],
                 out_dir: Path, respawn: Callable[[str, int], int | None] | None = None) -> None:
        self._path = Path(out_dir) / FAULTS_CSV
        self._pids = dict(pids)
        self._respawn = respawn  # (car, restart number) -> PID of the new process
        self.restarts: dict[str, int] = {}
        self.rows: list[dict[str, Any]] = planned_rows(faults)
        self._todo: list[tuple[float, str, str, int]] = []  # (t, car, action, signal)
        for f in faults:
            if f.kind == "kill":
                self._todo.append((f.at_s, f.car, "kill", signal.SIGKILL))
            elif f.kind == "pause":
                self._todo.append((f.at_s, f.car, "stop", signal.SIGSTOP))
                # until_s is set for every kind but kill:
                self._todo.append((float(f.until_s), f.car, "cont", signal.SIGCONT))  # type: ignore[arg-type]
            elif f.kind == "restart":
                self._todo.append((f.at_s, f.car, "kill", signal.SIGKILL))
                # until_s is set for every kind but kill:
                self._todo.append((float(f.until_s), f.car, "restart", 0))  # type: ignore[arg-type]
        self._todo.sort()
        self._kind = {(f.car, a): f.kind for f in faults
                      for a in ("kill", "stop", "cont", "restart")}
        self._stopped: set[str] = set()
        self.killed: set[str] = set()  # cars whose process is dead by a declared fault
        self.killed_pids: set[int] = set()  # processes ended by a declared kill (not crashes)
        write_faults_csv(self._path, self.rows)

    @property
    def pending(self) -> bool:
        """True while some action is still to come."""
        return bool(self._todo)

    def next_due_s(self) -> float:
        """Run-clock time of the next action, s (inf when none is left)."""
        return self._todo[0][0] if self._todo else math.inf

    def poll(self, t_run_s: float) -> list[str]:
        """Apply every action due by t_run_s (s); return short descriptions of what was done."""
        done = []
        while self._todo and self._todo[0][0] <= t_run_s:
            t_plan, car, action, sig = self._todo.pop(0)
            pid = self._pids.get(car)
            if action == "restart":
                n = self.restarts.get(car, 0) + 1
                pid = self._respawn(car, n) if self._respawn is not None else None
                self.restarts[car] = n
                if pid is not None:
                    self._pids[car] = pid
            elif pid is not None and car not in self.killed:
                try:
                    os.killpg(pid, sig)
                    if sig == signal.SIGKILL:
                        self.killed_pids.add(pid)
                except ProcessLookupError:
                    pid = None
            if action == "kill":
                self.killed.add(car)
            elif action == "restart":
                self.killed.discard(car)
            elif action == "stop":
                self._stopped.add(car)
            else:
                self._stopped.discard(car)
            self.rows.append({"car": car, "kind": self._kind[(car, action)], "action": action,
                              "t_planned_s": t_plan, "t_applied_s": t_run_s,
                              "pid": "" if pid is None else pid})
            done.append(f"fault: {action} {car} at t = {t_run_s:.3f} s (planned {t_plan:.3f})")
        if done:
            write_faults_csv(self._path, self.rows)
        return done

    def finish(self) -> None:
        """SIGCONT every car still stopped, then write faults.csv."""
        for car in list(self._stopped):
            pid = self._pids.get(car)
            if pid is not None:
                try:
                    os.killpg(pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
        self._stopped.clear()
        write_faults_csv(self._path, self.rows)
