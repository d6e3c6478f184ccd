"""The memory a run's tables need, and the longest ``duration_s`` this machine can hold.

A run keeps every car's telemetry rows in memory at least once: the one-process harness
allocates them before its first tick (``agents.harness``: n_ticks x TELEMETRY_COLUMNS float64
per car), and the recorder reads each finished table to compute ``metrics.json``. So a
scenario whose rows would not fit in this machine's physical memory is refused before anything
starts, naming the field, instead of failing on an allocation (or, distributed, only at its
end after filling the disk).
"""

from __future__ import annotations

import os

from agents.car import TELEMETRY_COLUMNS

BYTES_PER_VALUE = 8  # float64


def run_memory_bytes(n_cars: int, duration_s: float, control_rate_hz: float) -> float:
    """Bytes of every car's telemetry rows of a run: n_cars x ticks x columns x 8."""
    ticks = duration_s * control_rate_hz
    return float(n_cars) * ticks * len(TELEMETRY_COLUMNS) * BYTES_PER_VALUE


def physical_memory_bytes() -> int:
    """This machine's physical memory, bytes."""
    return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))


def duration_problem(n_cars: int, duration_s: float, control_rate_hz: float,
                     where: str = "scenario.duration_s") -> str | None:
    """``where: message`` when the run's rows need more than this machine's memory; None if
    they fit (or the inputs are not numbers: their own fields report that)."""
    try:
        need = run_memory_bytes(int(n_cars), float(duration_s), float(control_rate_hz))
    except (TypeError, ValueError, OverflowError):
        return None
    have = physical_memory_bytes()
    if need <= have:
        return None
    longest = have / (n_cars * control_rate_hz * len(TELEMETRY_COLUMNS) * BYTES_PER_VALUE)
    return (f"{where}: {float(duration_s):g} s of {n_cars} car(s) at {control_rate_hz:g} Hz "
            f"needs {need / 1e9:.3g} GB of memory for its telemetry rows, and this machine "
            f"has {have / 1e9:.3g} GB: at most {longest:.0f} s")
