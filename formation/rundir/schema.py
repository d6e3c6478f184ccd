"""Columns of the run directory's tables that a writer without a table library needs.

A car process batches its loop-timing rows for the recorder (``formation/process/car.py``) and
must not load pyarrow to know their columns; ``formation/rundir/directory.py`` (which writes the
tables) reads them from here.
"""

from __future__ import annotations

TIMING_COLUMNS: tuple[str, ...] = (
    "tick", "t_s", "lateness_s", "compute_s", "sample_to_actuation_s", "skipped",
)  # fmt: skip
"""``timing/<car_id>.parquet``: tick index, tick time t_k (s), lateness (s), compute time (s),
sampling-to-actuation time (s), ticks skipped before this one."""

__all__ = ["TIMING_COLUMNS"]
