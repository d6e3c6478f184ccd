"""CPU time the hypervisor took from this machine during a run ("steal"): the host's own noise.

On a virtual machine the host may deschedule a vCPU. Linux counts that time in the 8th field
of ``/proc/stat``'s ``cpu`` line (steal, in ``USER_HZ`` ticks, summed over the CPUs). While a
vCPU is descheduled, nothing on it runs: a bare loop that only sleeps to a 1 kHz grid is late
exactly then (``python -m bench.bench_runtime --only floor``). On the 2-core Firecracker VM of
the issue-9 measurements the late ticks of every real-time figure rose and fell with it (0.1 to
6 % late for the same code), so each car records it over its control loop and
``metrics.json["realtime"]`` reports it beside the late ticks: a run that did not hold real
time says how much of the machine the host itself took away meanwhile.

``StealMeter`` measures one interval; ``steal_fraction`` is the steal time divided by the
interval's wall time times the number of CPUs the kernel counts (``os.cpu_count()``), so 0.01
means the host took 1 % of the machine. ``None`` where ``/proc/stat`` has no steal field
(bare metal without it, or not Linux).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

STAT_PATH = Path("/proc/stat")
STEAL_FIELD = 8  # after "cpu": user nice system idle iowait irq softirq steal (1-based)


def read_steal_s(path: Path = STAT_PATH) -> float | None:
    """The machine's total steal time since boot, s (all CPUs summed); None if unavailable."""
    try:
        with open(path, encoding="ascii") as f:
            for line in f:
                fields = line.split()
                if fields and fields[0] == "cpu":
                    if len(fields) <= STEAL_FIELD:
                        return None
                    return int(fields[STEAL_FIELD]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError):
        return None
    return None


@dataclass
class StealMeter:
    """Steal over the interval between ``start()`` and ``stop()`` (or a ``with`` block)."""

    path: Path = STAT_PATH
    n_cpus: int = field(default_factory=lambda: os.cpu_count() or 1)
    steal_s: float | None = None
    wall_s: float = 0.0
    _s0: float | None = None
    _t0: float = 0.0

    def start(self) -> None:
        self._s0, self._t0 = read_steal_s(self.path), time.monotonic()

    def stop(self) -> None:
        s1 = read_steal_s(self.path)
        self.wall_s = time.monotonic() - self._t0
        self.steal_s = None if s1 is None or self._s0 is None else max(0.0, s1 - self._s0)

    def __enter__(self) -> StealMeter:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def steal_fraction(self) -> float | None:
        """Steal time / (wall time x CPUs), 0..1; None when not measured."""
        if self.steal_s is None or self.wall_s <= 0.0:
            return None
        return self.steal_s / (self.wall_s * self.n_cpus)

    def as_dict(self) -> dict[str, float]:
        """The figures for a car's final report (``runtime``); empty when not measured."""
        frac = self.steal_fraction
        if frac is None or self.steal_s is None:
            return {}
        return {"host_steal_s": self.steal_s, "host_steal_fraction": frac}
