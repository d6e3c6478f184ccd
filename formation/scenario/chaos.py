"""Randomised fault campaigns: the ``[chaos]`` table and the schedule it draws.

Scenario syntax (validated; an error names ``chaos.<field>``)::

    [chaos]
    seed = 7                  # the draw's seed (``formation chaos --seed`` overrides it)
    rate_per_min = 6.0        # mean faults per minute (a Poisson process), > 0
    kinds = ["kill", "pause", "partition", "restart"]
    min_gap_s = 12.0          # at least this long from one fault's end to the next's start
    min_len_s = 0.5           # a pause, partition or restart lasts this long at least, s
    max_len_s = 3.0           # ... and at most this long, s
    settle_s = 5.0            # no fault before t = settle_s
    tail_s = 12.0             # no fault ends within tail_s of the run's end

``formation chaos`` reads this table (its defaults without one) and draws, from ``seed`` alone,
a schedule of ``[[faults]]`` entries (formation/scenario/faults.py) over the run: start times
from a Poisson process of rate ``rate_per_min``, each at least ``min_gap_s`` after the previous
fault ended, the kind uniformly from ``kinds``, the car uniformly from every car (the leader
included) not killed yet, the length uniformly in [min_len_s, max_len_s]. The draw uses its own
``random.Random(seed)``: the same seed, cars and duration give the same schedule on every
machine. ``formation run`` leaves the table aside.

Faults never overlap (one at a time in the whole formation), so each recovery is judged alone.
A router restart is not a kind: the fault machinery signals car processes and cuts links, and
the run's router lives inside the launcher.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from formation.scenario.faults import FaultSection

ChaosKind = Literal["kill", "pause", "partition", "restart"]
ALL_KINDS: tuple[ChaosKind, ...] = ("kill", "pause", "partition", "restart")


class ChaosSection(BaseModel):
    """``[chaos]``: how ``formation chaos`` draws a random fault schedule (module docstring of
    formation/scenario/chaos.py)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    seed: int = Field(default=0, ge=0, description="seed of the draw")
    rate_per_min: float = Field(default=6.0, gt=0.0, le=600.0, allow_inf_nan=False,
                                description="mean faults per minute")
    kinds: list[ChaosKind] = Field(
        default_factory=lambda: list(ALL_KINDS), min_length=1,
        description="the fault kinds drawn from")
    min_gap_s: float = Field(default=12.0, ge=0.0, allow_inf_nan=False,
                             description="from one fault's end to the next one's start, s")
    min_len_s: float = Field(default=0.5, gt=0.0, allow_inf_nan=False,
                             description="shortest pause, partition or restart, s")
    max_len_s: float = Field(default=3.0, gt=0.0, allow_inf_nan=False,
                             description="longest pause, partition or restart, s")
    settle_s: float = Field(default=5.0, ge=0.0, allow_inf_nan=False,
                            description="no fault before this run-clock time, s")
    tail_s: float = Field(default=12.0, ge=0.0, allow_inf_nan=False,
                          description="no fault ends within this long of the run's end, s")

    @model_validator(mode="after")
    def _check(self) -> ChaosSection:
        if self.max_len_s < self.min_len_s:
            raise ValueError(f"max_len_s: must be >= min_len_s = {self.min_len_s!r}, "
                             f"got {self.max_len_s!r}")
        if len(set(self.kinds)) != len(self.kinds):
            raise ValueError(f"kinds: each kind once, got {list(self.kinds)}")
        return self


def draw_faults(chaos: ChaosSection, car_ids: Sequence[str], duration_s: float
                ) -> list[FaultSection]:
    """The fault schedule `chaos` draws for these cars over [0, duration_s] (module docstring);
    empty when the run is too short for one fault."""
    rng = random.Random(chaos.seed)
    alive = list(car_ids)
    end_by = duration_s - chaos.tail_s
    out: list[FaultSection] = []
    t = chaos.settle_s
    while alive:
        t += rng.expovariate(chaos.rate_per_min / 60.0)
        kind = rng.choice(chaos.kinds)
        car = rng.choice(alive)
        length = rng.uniform(chaos.min_len_s, chaos.max_len_s)
        at = round(t, 3)
        until = None if kind == "kill" else round(at + length, 3)
        if (until if until is not None else at) > end_by or not math.isfinite(at):
            break
        out.append(FaultSection(car=car, kind=kind, at_s=at, until_s=until))
        if kind == "kill":
            alive.remove(car)
        t = (until if until is not None else at) + chaos.min_gap_s
    return out
