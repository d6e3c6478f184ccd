"""A car's computer failing in one process: kill, pause and restart in `agents.harness.simulate`.

The in-process equivalent of the ``[[faults]]`` the launcher applies to real processes
(``formation/scenario/faults.py``), applied at the first control tick t_k >= the fault's time:

- ``kill`` at at_s: the car's computer stops. It no longer ticks, publishes or receives, and its
  telemetry ends there (a killed process records nothing more either). Its followers are told at
  once (``Car.predecessor_alive(False)``): the equivalent of the liveliness token that vanishes
  within milliseconds of a SIGKILL. They rest without waiting for the stale timeout.
- ``pause`` on [at_s, until_s): the computer is frozen. No tick, no publishing, no receiving
  (samples wait in its inbox), no telemetry rows. At the first tick after until_s the car ticks
  again: ``Car.tick`` moves the plant over the frozen interval under the held input, as the
  car process does after SIGCONT, and the waiting samples are delivered. Followers notice through
  the stale policy. (Distributed, the frozen process's token also vanishes when its lease expires,
  ~0.9 s; the stale policy has acted before that. Not modelled here.)
- ``restart``: killed at at_s as above; at until_s a new ``Car`` (a new computer: fresh
  controller, empty history, publish sequence from 0, incarnation + 1) starts where the old one
  died, at speed 0 (``Car.restart_at``), and rejoins through the catch-up (a follower onto its
  predecessor's delayed path, the leader onto its own reference). Its followers are told
  it is back (``predecessor_alive(True)``) and receive the new incarnation's samples.

Pure (no clock, no I/O).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from agents.car import Car

ComputerKind = Literal["kill", "pause", "restart"]


@dataclass(frozen=True, slots=True)
class ComputerFault:
    """One fault of a car's computer (times in s, run clock; until_s None for a kill)."""

    car_id: str
    kind: ComputerKind
    at_s: float
    until_s: float | None = None


class Computers:
    """The state of every car's computer over a simulation (module docstring).

    Parameters
    ----------
    faults : the computer faults of the run.
    followers_of : car id -> ids of the cars that follow it.
    new_car : car id -> a fresh ``Car`` for that id (a restart's new computer).
    """

    def __init__(self, faults: Iterable[ComputerFault], followers_of: Mapping[str, Sequence[str]],
                 new_car: Callable[[str], Car]) -> None:
        self._events: list[tuple[float, str, str]] = []  # (t, car, action)
        for f in faults:
            if f.kind == "kill":
                self._events.append((f.at_s, f.car_id, "kill"))
            elif f.kind in ("pause", "restart"):
                if f.until_s is None:
                    raise ValueError(f"{f.kind} of {f.car_id!r} needs until_s")
                first, second = ("stop", "cont") if f.kind == "pause" else ("kill", "restart")
                self._events += [(f.at_s, f.car_id, first), (f.until_s, f.car_id, second)]
            else:
                raise ValueError(f"unknown computer fault kind {f.kind!r}")
        self._events.sort()
        self._followers = followers_of
        self._new_car = new_car
        self._down: set[str] = set()
        self.incarnation: dict[str, int] = {}
        self.applied: list[tuple[str, str, float]] = []  # (car, action, tick time)

    def running(self, car_id: str) -> bool:
        """True while the car's computer runs."""
        return car_id not in self._down

    def update(self, t_s: float, cars: list[Car]) -> list[str]:
        """Apply every action due by the tick time t_s (s) to `cars` (chain order; a restart
        replaces its entry); the ids of the cars restarted (their publish sequence restarts)."""
        restarted = []
        while self._events and self._events[0][0] <= t_s + 1e-12:
            _, car_id, action = self._events.pop(0)
            self.applied.append((car_id, action, float(t_s)))
            if action in ("kill", "stop"):
                self._down.add(car_id)
            else:
                self._down.discard(car_id)
            if action == "restart":
                i = next(i for i, c in enumerate(cars) if c.car_id == car_id)
                x, y, th, _ = cars[i].plant.state.tolist()
                car = self._new_car(car_id)
                car.restart_at(float(t_s), x, y, th)
                cars[i] = car
                self.incarnation[car_id] = self.incarnation.get(car_id, 0) + 1
                restarted.append(car_id)
            if action in ("kill", "restart"):  # liveliness: the token vanished / is back
                for c in cars:
                    if c.car_id in self._followers.get(car_id, ()):
                        c.predecessor_alive(action == "restart")
        return restarted
