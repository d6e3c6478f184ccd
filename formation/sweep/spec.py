"""The plan of a sweep: every job resolved and validated before the first one runs.

`plan` turns a scenario file, ``--set PATH=V1,V2`` values (``formation/scenario/overrides.py``),
a seed count and a clock into a `Sweep` of numbered `Job`s; `load_spec` reads a sweep
directory's ``sweep.json`` back (formation/sweep/runner.py has the layout).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.rundir.directory import read_json
from formation.scenario.document import ScenarioError
from formation.scenario.overrides import OverrideError, parse_set, read_toml, scenario_with

SWEEP_VERSION = 1
CLOCKS = ("inprocess", "virtual", "real")
PARALLEL_CLOCKS = ("inprocess", "virtual")  # also the clocks a Dask cluster runs


@dataclass(frozen=True)
class Job:
    """One run of the sweep: its number, name and overrides (``scenario.seed`` included)."""

    index: int
    name: str
    values: dict[str, Any]  # the swept paths' values
    seed: int

    @property
    def overrides(self) -> dict[str, Any]:
        return {**self.values, "scenario.seed": self.seed}


@dataclass(frozen=True)
class Sweep:
    """A resolved, validated sweep (see :func:`plan`)."""

    scenario: Path
    sets: list[tuple[str, list[Any]]]
    seeds: int
    clock: str
    duration_s: float | None
    jobs: list[Job]

    def spec(self) -> dict[str, Any]:
        """What identifies the sweep (``sweep.json``); ``--jobs`` and the executor are not part
        of it."""
        return {
            "version": SWEEP_VERSION,
            "scenario": str(self.scenario),
            "scenario_sha256": hashlib.sha256(self.scenario.read_bytes()).hexdigest(),
            "sets": [[p, v] for p, v in self.sets],
            "seeds": self.seeds,
            "clock": self.clock,
            "duration_s": self.duration_s,
            "jobs": [{"job": j.name, "values": j.values, "seed": j.seed} for j in self.jobs],
        }


def plan(
    scenario: str | Path,
    sets: Sequence[str],
    seeds: int = 1,
    clock: str = "inprocess",
    duration_s: float | None = None,
) -> Sweep:
    """Resolve and validate every job; ScenarioError or ValueError naming the first bad input."""
    path = Path(scenario).resolve()
    base = read_toml(path)
    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"--seeds must be an integer >= 1, got {seeds!r}")
    if clock not in CLOCKS:
        raise ValueError(f"--clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    if duration_s is not None and not (0 < duration_s < math.inf):
        raise ValueError(f"--duration must be finite and > 0, got {duration_s!r}")
    parsed: list[tuple[str, list[Any]]] = [parse_set(s) for s in sets]
    if not parsed:
        raise ValueError("nothing to sweep: give at least one --set PATH=V1,V2,...")
    paths = [p for p, _ in parsed]
    if len(set(paths)) != len(paths):
        twice = sorted({p for p in paths if paths.count(p) > 1})
        raise ValueError(f"a path is given twice: {twice}")
    if "scenario.seed" in paths and seeds > 1:
        raise ValueError("--set scenario.seed and --seeds > 1 both choose the seed: use one")
    section = base.get("scenario")
    seed0 = int(section.get("seed", 0)) if isinstance(section, dict) else 0
    points = list(itertools.product(*(v for _, v in parsed)))
    n = len(points) * seeds
    width = max(3, len(str(n - 1)))
    jobs: list[Job] = []
    for point in points:
        values = dict(zip(paths, point, strict=True))
        for r in range(seeds):
            seed = int(values.get("scenario.seed", seed0 + r))
            jobs.append(Job(len(jobs), f"{len(jobs):0{width}d}", values, seed))
    problems: list[str] = []
    checked: set[str] = set()
    for job in jobs:
        key = json.dumps(job.overrides, sort_keys=True, default=str)
        if key in checked:
            continue
        checked.add(key)
        try:
            scenario_with(path, job.overrides)
        except ScenarioError as exc:
            problems += [p for p in exc.problems if p not in problems]
        except (OverrideError, ValueError) as exc:
            if str(exc) not in problems:
                problems.append(str(exc))
    if problems:
        raise ScenarioError(str(scenario), problems)
    return Sweep(path, parsed, seeds, clock, duration_s, jobs)


def load_spec(out: str | Path) -> Mapping[str, Any]:
    """``DIR/sweep.json``; ValueError if ``out`` is not a sweep directory."""
    p = Path(out) / "sweep.json"
    if not p.is_file():
        raise ValueError(f"{out} is not a sweep directory (no sweep.json)")
    return read_json(p)
