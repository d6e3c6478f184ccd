"""The tables of a run directory: each kind, where its files go, and its declared columns.

The columns are declared once, each a ``linklog.column.Column`` (name, unit, meaning, dtype): the
car's telemetry by the car (``agents.car.TELEMETRY_SCHEMA``) and its law (the GPI laws'
``agents.laws.gpi.B_SCHEMA``; a user law's own columns may be undeclared), the link log by the
package both its writers share (``linklog.LINK_SCHEMA``), and here the three the product adds:
the error columns (`ERROR_SCHEMA`), loop timing (`TIMING_SCHEMA`) and a ROS 2 body's table
(`BODY_SCHEMA`; the names of the last two also in ``formation/rundir/schema.py``, for the car
process). The writer (``formation/rundir/directory.py``) stores each column with its declared
dtype, and ``meta.json`` (``formation/rundir/meta.py``) and ``docs/run-directory.md`` describe
them from here.
"""

from __future__ import annotations

from dataclasses import dataclass

from agents.car import TELEMETRY_SCHEMA
from agents.laws import builtin_law_schema
from agents.laws.gpi import B_SCHEMA
from agents.laws.gpi_truth import TRUTH_SCHEMA
from formation.rundir import schema
from linklog import LINK_SCHEMA
from linklog.column import Column, column_names

ERROR_SCHEMA: tuple[Column, ...] = (
    Column("err_local_m", "m", "local error from true positions: leader |p_L - p*|, follower "
           "|p_k(t) - p_{k-1}(t - T)|"),
    Column("err_global_m", "m", "global error from true positions, follower "
           "|p_k(t) - p_L(t - D_k)| (D_k: the delays down the chain summed); NaN for the leader"),
)
"""Appended to ``cars/<id>.parquet`` when a run is finalised (errors need every car's true path,
``formation/analysis/metrics.py``)."""

TIMING_SCHEMA: tuple[Column, ...] = (
    Column("tick", "", "k, the tick's index on the grid t_k = k / f", "int64"),
    Column("t_s", "s", "t_k on the car's own clock"),
    Column("lateness_s", "s", "when the tick ran minus t_k"),
    Column("compute_s", "s", "the tick's own work, wall time"),
    Column("sample_to_actuation_s", "s", "from the sampling time to the input being applied"),
    Column("skipped", "", "ticks the loop jumped over just before this one (after its computer "
           "was frozen)", "int64"),
)
"""Loop timing of a real-time car process, one row per control tick."""

BODY_SCHEMA: tuple[Column, ...] = (
    Column("t_s", "s", "run-clock time: of the tick that sent the command (event 0), or when "
           "the odometry arrived (event 1)"),
    Column("event", "", "0 a command sent to the body, 1 an odometry message accepted", "int64"),
    Column("v_mps", "m/s", "speed: the command's (event 0) or the odometry's twist (event 1)"),
    Column("w_radps", "rad/s", "turn rate: the command's or the odometry's twist"),
    Column("x_m", "m", "odometry pose, x (NaN for a command)"),
    Column("y_m", "m", "odometry pose, y (NaN for a command)"),
    Column("yaw_rad", "rad", "odometry pose, yaw (NaN for a command)"),
    Column("stamp_s", "s", "the odometry's header stamp on the run clock (NaN for a command)"),
)
"""A ROS 2 body's table (``formation/ros2/body.py``): one row per command sent and per
odometry accepted."""

ERROR_COLUMNS: tuple[str, ...] = column_names(ERROR_SCHEMA)
TIMING_COLUMNS: tuple[str, ...] = column_names(TIMING_SCHEMA)
BODY_COLUMNS: tuple[str, ...] = column_names(BODY_SCHEMA)
if (TIMING_COLUMNS, BODY_COLUMNS) != (schema.TIMING_COLUMNS, schema.BODY_COLUMNS):
    raise RuntimeError("formation/rundir/schema.py (the names the car process batches by) and "
                       "the declarations here must list the same columns")  # a coding error


@dataclass(frozen=True, slots=True)
class TableKind:
    """One kind of table of a run directory.

    Attributes
    ----------
    directory : the subdirectory that holds its files (``cars``)
    file : the file name pattern inside it (``{car_id}.parquet``)
    meaning : one line: what a row is
    columns : the declared columns, in file order
    """

    directory: str
    file: str
    meaning: str
    columns: tuple[Column, ...]

    @property
    def names(self) -> tuple[str, ...]:
        """The column names, in file order."""
        return column_names(self.columns)

    def column(self, name: str) -> Column | None:
        """The declaration of column `name`, or None if this kind has none of that name."""
        return next((c for c in self.columns if c.name == name), None)


TABLE_KINDS: tuple[TableKind, ...] = (
    TableKind("cars", "{car_id}.parquet", "telemetry of one car: one row per control tick, for "
              "t >= 0, the state at the start of the tick: the runtime's columns, the law's "
              "own (here the GPI laws'), the observer's truth where it is known, then the "
              "error columns added when the run is finalised",
              TELEMETRY_SCHEMA + B_SCHEMA + TRUTH_SCHEMA + ERROR_SCHEMA),
    TableKind("links", "{src}__{dst}.parquet", "ground truth of one link: one row per copy of "
              "a sample the source published that reached the receiver", LINK_SCHEMA),
    TableKind("timing", "{car_id}.parquet", "loop timing of one real-time car process: one row "
              "per control tick (real-time distributed runs only)", TIMING_SCHEMA),
    TableKind("body", "{car_id}.parquet", "a ROS 2 body's commands and odometry: one row per "
              "command sent and per odometry message accepted (cars with a ROS 2 body only)",
              BODY_SCHEMA),
)
"""Every kind of table, in the order of the run directory's layout."""


def telemetry_column(name: str) -> Column | str:
    """The declaration of telemetry column `name` (the runtime's, a built-in law's, the
    observer's truth, the error columns), or the bare name for a column none declares (a user
    law's own: float64)."""
    return TABLE_KINDS[0].column(name) or _LAW_COLUMNS.get(name) or name


_LAW_COLUMNS: dict[str, Column] = {c.name: c for c in builtin_law_schema()}


def table_kind(directory: str) -> TableKind:
    """The kind of table stored in subdirectory `directory` (KeyError if none)."""
    for kind in TABLE_KINDS:
        if kind.directory == directory:
            return kind
    raise KeyError(f"no kind of table lives in {directory!r}/")


__all__ = ["BODY_COLUMNS", "BODY_SCHEMA", "ERROR_COLUMNS", "ERROR_SCHEMA", "TABLE_KINDS",
           "TIMING_COLUMNS", "TIMING_SCHEMA", "TableKind", "table_kind", "telemetry_column"]
