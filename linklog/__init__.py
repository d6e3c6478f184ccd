"""The per-link sample log: its one table schema and its one implementation.

A leaf package (standard library and numpy only) so that both the one-process harness
(``agents/``) and the receiving side of the bus (``bus/``) write the same table, which the run
directory stores as ``links/<src>__<dst>`` (``formation.rundir.directory``); `LINK_SCHEMA`
declares its columns (``linklog.column.Column``: name, unit, meaning, dtype). One row per copy
of a sample that reached the receiver's impairment stage.
"""

from __future__ import annotations

import math

import numpy as np

from linklog.column import Column, column_names

#: The link table, declared once (`Column`: name, unit, meaning, dtype), in column order.
LINK_SCHEMA: tuple[Column, ...] = (
    Column("seq", "", "the sample's sequence number", "int64"),
    Column("t_source_s", "s", "when the source took the sample (its run clock)"),
    Column("t_arrival_s", "s", "when the copy reached the receiver, before the injected "
           "impairment (in the one-process harness: t_source_s)"),
    Column("injected_delay_s", "s", "the delay the impairment added (NaN if dropped)"),
    Column("t_receive_s", "s", "when the copy entered the follower's history (NaN if dropped "
           "or never released)"),
    Column("dropped", "", "1 if the impairment dropped the copy", "int64"),
    Column("duplicate", "", "1 for the extra copy of a duplicated sample", "int64"),
)
#: Columns of a link table, in order.
LINK_COLUMNS: tuple[str, ...] = column_names(LINK_SCHEMA)
_INT_COLUMNS = frozenset(c.name for c in LINK_SCHEMA if c.dtype == "int64")

__all__ = ["LINK_COLUMNS", "LINK_SCHEMA", "Column", "LinkLog", "column_names"]


class LinkLog:
    """Column buffers of one link table; rows are added as copies arrive."""

    __slots__ = ("_cols", "_base")

    def __init__(self) -> None:
        self._cols: dict[str, list[float]] = {c: [] for c in LINK_COLUMNS}
        self._base = 0  # index of the first row held (rows taken before it)

    def add(
        self, seq: int, t_source_s: float, t_arrival_s: float, injected_delay_s: float,
        t_receive_s: float = math.nan, dropped: bool = False, duplicate: bool = False,
    ) -> int:
        """Append one row; return its index (for :meth:`received`; counts taken rows too)."""
        c = self._cols
        c["seq"].append(seq)
        c["t_source_s"].append(t_source_s)
        c["t_arrival_s"].append(t_arrival_s)
        c["injected_delay_s"].append(injected_delay_s)
        c["t_receive_s"].append(t_receive_s)
        c["dropped"].append(1 if dropped else 0)
        c["duplicate"].append(1 if duplicate else 0)
        return self._base + len(c["seq"]) - 1

    def received(self, row: int, t_receive_s: float) -> None:
        """Set the time row ``row`` (not yet taken) was handed to the follower, s."""
        self._cols["t_receive_s"][row - self._base] = t_receive_s

    def __len__(self) -> int:
        return len(self._cols["seq"])

    def table(self) -> dict[str, np.ndarray]:
        """The rows so far as arrays (int64 for seq and the flags, float64 otherwise)."""
        return {
            k: np.asarray(v, dtype=np.int64 if k in _INT_COLUMNS else np.float64)
            for k, v in self._cols.items()
        }

    def take(self) -> dict[str, np.ndarray]:
        """:meth:`table`, then clear the buffers."""
        return self.take_settled(final=True)

    def take_settled(self, final: bool = False) -> dict[str, np.ndarray]:
        """Take the rows up to the first unsettled one (neither dropped nor received), as
        :meth:`table` does; every row when ``final``. Later rows wait, so order is kept."""
        c = self._cols
        k = len(c["seq"])
        if not final:
            dropped, rec = c["dropped"], c["t_receive_s"]
            k = next((i for i in range(k) if not dropped[i] and rec[i] != rec[i]), k)
        out = {
            name: np.asarray(v[:k], dtype=np.int64 if name in _INT_COLUMNS else np.float64)
            for name, v in c.items()
        }
        for v in c.values():
            del v[:k]
        self._base += k
        return out
