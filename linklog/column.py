"""The declaration of one column of a run table: name, storage type, unit and meaning.

Every table of a run directory is declared once, as a tuple of `Column` (the car's telemetry in
``agents/car.py``, the link log in this package, loop timing and the error columns in
``formation/rundir/tables.py``); the tuple of names, the Parquet schema, ``meta.json`` and the
documentation are derived from it. Here, in the leaf package that ``agents/`` and ``bus/`` both
import, so that the pure packages can declare their tables without importing ``formation/``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

#: The storage types a column can have: IEEE-754 double (stored exactly), or a 64-bit integer
#: (sequence numbers, counters, modes and 0/1 flags).
DTYPES: tuple[str, ...] = ("float64", "int64")


@dataclass(frozen=True, slots=True)
class Column:
    """One column of a run table.

    Attributes
    ----------
    name : str
        The column's name in the file: the signal's name with its unit as a suffix where it has
        one (``x_m``, ``t_s``).
    unit : str
        SI unit (``s``, ``m``, ``rad``, ``m/s``, ``m/s^2``, ``rad/s``); ``1`` for a dimensionless
        quantity; empty for a code, a flag, an index or a count.
    meaning : str
        One line: what the value is.
    dtype : str
        One of `DTYPES`. An ``int64`` column holds integral values only; the writer refuses
        anything else.
    """

    name: str
    unit: str
    meaning: str
    dtype: str = "float64"

    def __post_init__(self) -> None:
        if not self.name or not self.name.isidentifier():
            raise ValueError(f"column name {self.name!r}: expected a Python identifier")
        if self.dtype not in DTYPES:
            raise ValueError(f"column {self.name!r}: dtype {self.dtype!r} not in {DTYPES}")
        if not self.meaning or "\n" in self.meaning:
            raise ValueError(f"column {self.name!r}: the meaning is one non-empty line")


def column_names(columns: Iterable[Column]) -> tuple[str, ...]:
    """The names of `columns`, in order."""
    return tuple(c.name for c in columns)


__all__ = ["DTYPES", "Column", "column_names"]
