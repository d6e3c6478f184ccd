"""Faults of real processes on a schedule: the ``[[faults]]`` table, and who applies it.

Scenario syntax (validated; an error names ``faults[i].<field>``)::

    [[faults]]
    car = "L"            # the car whose process (or links) the fault hits
    kind = "kill"        # "kill" | "pause" | "partition" | "restart"
    at_s = 20.0          # run-clock time the fault starts, s (>= 0)
    until_s = 23.0       # when it ends, s (> at_s); required except for kill, forbidden there

What each kind means, and who applies it:

- ``partition``: every link to and from the car loses everything in [at_s, until_s). A bus-layer
  impairment: the windows are added to the ``outages`` of the receive-side impairment of each
  link whose publisher or receiver is the car (``with_partitions``, used by
  ``Scenario.link_impairments``), so it acts the same way in a distributed run and under
  ``--inprocess``, with its ground truth in ``links/``.
- ``kill``: the launcher sends SIGKILL to the car's process group at at_s (run clock). The run
  still ends with exit 0 when everything else behaved: the recorder does not wait for a final
  report of a car with a declared kill and the launcher does not count its exit as a crash. An
  undeclared crash still stops the run with exit 1.
- ``pause``: SIGSTOP at at_s, SIGCONT at until_s. While the car's computer is frozen its plant
  keeps moving under the last input: the car process's next tick after SIGCONT is a late tick,
  and ``agents.car.Car.tick`` first integrates the plant over the frozen interval with the held
  input (zero-order hold) before it measures and controls again (its timing table counts the
  ticks jumped over, ``skipped``). Its followers notice through the stale policy.
- ``restart``: SIGKILL at at_s; at until_s a new process of the car starts where the old one
  died, at speed 0, with a new incarnation, and rejoins: a follower through its catch-up once
  its reference is fresh, the leader through the same catch-up onto its own reference p*(t)
  (``agents/leader.py`` ``start_at_rest``). The followers of a restarted car rest when its
  token vanishes and reacquire the new incarnation.

A killed predecessor is noticed by its followers from its liveliness token (``bus.liveliness.
PredecessorWatch``): they rest at once instead of waiting for the stale timeout.

Under ``--inprocess`` the computer faults (kill, pause, restart) are applied by the harness
(``agents/computer_faults.py``, same meanings; a kill is told to the followers at once, the
equivalent of the token) and partitions by the links.

Ground truth: ``<run>/faults.csv`` with one row per action: ``car, kind, action`` (``partition``,
``kill``, ``stop``, ``cont``), ``t_planned_s`` (the schedule), ``t_applied_s`` (run clock when
the launcher sent the signal; the planned time for partitions, applied by the impairment
model), ``pid`` (empty for partitions).
"""

from __future__ import annotations

import csv
import difflib
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from agents.computer_faults import ComputerFault

FAULT_KINDS = ("kill", "pause", "partition", "restart")
FAULTS_CSV = "faults.csv"
FAULT_COLUMNS: tuple[str, ...] = ("car", "kind", "action", "t_planned_s", "t_applied_s", "pid")
COMPUTER_KINDS = frozenset({"kill", "pause", "restart"})  # faults of the car's computer


class FaultSection(BaseModel):
    """One ``[[faults]]`` entry (module docstring)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    car: str = Field(description="the car the fault hits")
    kind: Literal["kill", "pause", "partition", "restart"] = Field(description="what happens")
    at_s: float = Field(ge=0.0, allow_inf_nan=False, description="run-clock start, s")
    until_s: float | None = Field(
        default=None, allow_inf_nan=False, description="run-clock end, s (not for kill)"
    )

    @model_validator(mode="after")
    def _check_window(self) -> FaultSection:
        if self.kind == "kill":
            if self.until_s is not None:
                raise ValueError("until_s: a kill has no end (use kind = \"restart\")")
        elif self.until_s is None:
            raise ValueError(f"until_s: required for kind = {self.kind!r}")
        elif not self.until_s > self.at_s:
            raise ValueError(f"until_s: must be > at_s = {self.at_s!r}, got {self.until_s!r}")
        return self


def fault_problems(faults: Sequence[FaultSection], car_ids: Sequence[str]) -> Iterator[str]:
    """Cross-field checks, each ``faults[i].field: message``: the car exists; at most one
    process fault (kill, pause, restart) of one car at a time; nothing after a kill."""

    known = ", ".join(car_ids)
    spans: dict[str, list[tuple[float, float, int]]] = {}
    for i, f in enumerate(faults):
        if f.car not in car_ids:
            close = difflib.get_close_matches(f.car, list(car_ids), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            yield f"faults[{i}].car: no car has id {f.car!r}{hint}; cars: {known}"
            continue
        if f.kind == "partition":
            continue
        # until_s is set for every kind but kill:
        end = math.inf if f.kind == "kill" else float(f.until_s)  # type: ignore[arg-type]
        for a, b, j in spans.get(f.car, []):
            if f.at_s < b and a < end:
                yield (f"faults[{i}].at_s: overlaps faults[{j}] of car {f.car!r} "
                       "(one kill, pause or restart at a time)")
        spans.setdefault(f.car, []).append((f.at_s, end, i))


def fault_problems_of_data(data: Any) -> list[str]:
    """:func:`fault_problems` on a raw scenario dict (entries that fail their own validation
    are skipped: pydantic reports those)."""
    if not isinstance(data, Mapping) or not isinstance(data.get("faults"), list):
        return []
    cars = data.get("cars")
    ids = [str(c["id"]) for c in (cars if isinstance(cars, list) else [])
           if isinstance(c, Mapping) and isinstance(c.get("id"), str)]
    faults: list[FaultSection] = []
    index: list[int] = []
    for i, f in enumerate(data["faults"]):
        try:
            faults.append(FaultSection.model_validate(f))
            index.append(i)
        except ValueError:
            continue
    out = []
    for line in fault_problems(faults, ids):
        j = int(line[len("faults["):line.index("]")])
        out.append(f"faults[{index[j]}]" + line[line.index("]") + 1:])
    return out


def partition_windows(faults: Iterable[FaultSection]) -> dict[str, list[tuple[float, float]]]:
    """[at_s, until_s) of every partition, per car."""
    out: dict[str, list[tuple[float, float]]] = {}
    for f in faults:
        if f.kind == "partition":
            # until_s is set for every kind but kill:
            out.setdefault(f.car, []).append((float(f.at_s), float(f.until_s)))  # type: ignore[arg-type]
    return out


def with_partitions(impairments: Mapping[tuple[str, str], Any],
                    faults: Iterable[FaultSection]) -> dict[tuple[str, str], Any]:
    """The links' ``ImpairmentConfig`` with every partition added to the outages of each link
    to or from the partitioned car."""
    windows = partition_windows(faults)
    out = dict(impairments)
    if not windows:
        return out
    for (src, dst), cfg in impairments.items():
        extra = windows.get(src, []) + windows.get(dst, [])
        if extra:
            merged = tuple(sorted({*map(tuple, cfg.outages), *extra}))
            out[(src, dst)] = type(cfg).model_validate({**cfg.model_dump(), "outages": merged})
    return out


def killed_cars(faults: Iterable[FaultSection]) -> frozenset[str]:
    """Cars whose process a declared fault kills (no final report is expected from them)."""
    return frozenset(f.car for f in faults if f.kind in ("kill", "restart"))


def killed_for_good(faults: Iterable[FaultSection]) -> frozenset[str]:
    """Cars a declared fault kills and nothing restarts (their telemetry ends there)."""
    restarted = {f.car for f in faults if f.kind == "restart"}
    return frozenset(f.car for f in faults if f.kind == "kill" and f.car not in restarted)


def computer_faults(faults: Iterable[FaultSection]) -> list[Any]:
    """The kill, pause and restart faults as ``agents.computer_faults.ComputerFault`` (the
    ``--inprocess`` equivalent, applied by ``agents.harness.simulate``)."""

    # until_s is set for every kind but kill:
    return [ComputerFault(f.car, f.kind, float(f.at_s), f.until_s)  # type: ignore[arg-type]
            for f in faults if f.kind in COMPUTER_KINDS]


def inprocess_rows(faults: Iterable[FaultSection], control_rate_hz: float) -> list[dict[str, Any]]:
    """faults.csv rows of a ``--inprocess`` run: partitions at their planned times, computer
    faults at the first control tick at or after them (where the harness applies them)."""
    faults = list(faults)
    rows = planned_rows(faults)
    acts = {"kill": ("kill",), "pause": ("stop", "cont"), "restart": ("kill", "restart")}
    for f in faults:
        if f.kind in COMPUTER_KINDS:
            for action, t in zip(acts[f.kind], (f.at_s, f.until_s), strict=False):
                # until_s is set for computer faults but kill:
                t_tick = math.ceil(float(t) * control_rate_hz  # type: ignore[arg-type]
                                   - 1e-9) / control_rate_hz  # until_s is set: COMPUTER_KINDS
                rows.append({"car": f.car, "kind": f.kind, "action": action,
                             "t_planned_s": t, "t_applied_s": t_tick, "pid": ""})
    return rows


def planned_rows(faults: Iterable[FaultSection]) -> list[dict[str, Any]]:
    """faults.csv rows of the partitions (applied exactly at the planned times by the links)."""
    rows = []
    for f in faults:
        if f.kind == "partition":
            for action, t in (("partition", f.at_s), ("heal", f.until_s)):
                rows.append({"car": f.car, "kind": f.kind, "action": action,
                             "t_planned_s": t, "t_applied_s": t, "pid": ""})
    return rows


def write_faults_csv(path: Path, rows: Iterable[Mapping[str, Any]]) -> Path:
    """Write faults.csv (``FAULT_COLUMNS``; times with 17 significant digits)."""
    rows = sorted(rows, key=lambda r: (float(r["t_planned_s"]), str(r["car"])))
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(FAULT_COLUMNS)
        for r in rows:
            w.writerow([r["car"], r["kind"], r["action"], f"{float(r['t_planned_s']):.17g}",
                        "" if r["t_applied_s"] is None else f"{float(r['t_applied_s']):.17g}",
                        r["pid"]])
    return path
