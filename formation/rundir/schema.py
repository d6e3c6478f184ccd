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

BODY_COLUMNS: tuple[str, ...] = (
    "t_s", "event", "v_mps", "w_radps", "x_m", "y_m", "yaw_rad", "stamp_s",
)  # fmt: skip
"""A ROS 2 body's table (``formation/ros2/body.py``), one row per command sent (``event`` 0: the
Twist's v m/s and w rad/s, at the tick's run-clock time ``t_s``) and per odometry accepted
(``event`` 1: at its arrival, its twist, pose ``x_m, y_m, yaw_rad`` and header stamp ``stamp_s``,
both on the run clock, s)."""

__all__ = ["BODY_COLUMNS", "TIMING_COLUMNS"]
