"""Telemetry that car processes send to the recorder, and the progress reports of each car.

Only this module owns the wire format of what a car sends on its status and telemetry keys
(`bus.keys.RunKeys.status`, `.telemetry`); the bus's own messages (pose, control) are
`bus.messages`, whose ``SCHEMA_VERSION`` this module shares. A car never writes the run directory
itself: it batches the rows of its tables and publishes them on its telemetry key, so a car in
another container or on another machine is recorded exactly like a local one.

Wire format (msgpack map, short keys, schema version 1)::

    TableChunk  {"v": 1, "car": str, "table": "cars" | "links" | "timing" | "body", "seq": int,
                 "cols": [str, ...], "n": int, "data": bytes}   # float64, row-major, n x len(cols)
    CarReport   {"v": 1, "car": str, "state": str, "t_s": float, ...}   # see the model
    Receipt     {"v": 1, "car": str, "tables": {table: [[a, b], ...]}, "final": bool}
                # recorder -> car: the chunk seqs received, as ascending half-open ranges

``seq`` counts the chunks of one (car, table) from 0, so the recorder detects a missing chunk.
Telemetry is published reliably with blocking congestion control: losing recorded data is worse
than slowing a publisher by a few microseconds. The recorder confirms what it received with
receipts on the car's receipt key (`formation.process.delivery`: a car holds each chunk until then).
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from bus.messages import SCHEMA_VERSION  # one schema version for everything on the bus

TableName = Literal["cars", "links", "timing", "body"]
TABLE_NAMES: tuple[TableName, ...] = get_args(TableName)
MAX_CHUNK_BYTES = 8 * 1024 * 1024


class TableChunk(BaseModel):
    """A batch of rows of one table of one car (float64, row-major)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    v: Literal[1] = SCHEMA_VERSION
    car: str = Field(min_length=1, max_length=64)
    table: TableName
    seq: int = Field(ge=0)
    cols: list[str] = Field(min_length=1, max_length=256)
    n: int = Field(ge=0)
    data: bytes

    def to_array(self) -> np.ndarray:
        """Rows as an array of shape (n, len(cols))."""
        return np.frombuffer(self.data, dtype=np.float64).reshape(self.n, len(self.cols))


class CarReport(BaseModel):
    """A car's state and health, sent at a low rate (progress) and once at the end (summary).

    ``error_m`` is the error the car's own controller sees (measured position against its
    reference), for the progress display only; the run's metrics use true positions.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    v: Literal[1] = SCHEMA_VERSION
    car: str = Field(min_length=1, max_length=64)
    state: Literal["waiting", "preroll", "running", "stopped", "failed"]
    t_s: float = math.nan
    error_m: float = math.nan
    mode: int = 0
    samples: int = 0  # pose samples taken into the reference history
    lost: int = 0  # impairment drops plus sequence gaps
    rejected: dict[str, int] = Field(default_factory=dict)
    latency_p50_s: float = math.nan  # over the last report interval
    stale_s: float = 0.0
    guards: dict[str, int] = Field(default_factory=dict)
    history_outcomes: dict[str, int] = Field(default_factory=dict)
    chunks: dict[str, int] = Field(default_factory=dict)  # chunks sent per table (final report)
    runtime: dict[str, float | str] = Field(default_factory=dict)  # scheduling, sender counts
    message: str = ""


MAX_RECEIPT_RANGES = 4096  # ranges per table in one receipt (a receipt with more is rejected)


class Receipt(BaseModel):
    """What the recorder has received of one car (`formation.process.delivery`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    v: Literal[1] = SCHEMA_VERSION
    car: str = Field(min_length=1, max_length=64)
    tables: dict[TableName, list[tuple[int, int]]] = Field(default_factory=dict)
    final: bool = False  # the recorder has the car's final report

    @field_validator("tables")
    @classmethod
    def _ranges(cls, v: dict[str, list[tuple[int, int]]]) -> dict[str, list[tuple[int, int]]]:
        for table, ranges in v.items():
            if len(ranges) > MAX_RECEIPT_RANGES:
                raise ValueError(f"{table}: more than {MAX_RECEIPT_RANGES} ranges")
            end = -1
            for a, b in ranges:
                if not (0 <= a < b) or a <= end:
                    raise ValueError(f"{table}: ranges must be ascending and disjoint")
                end = b
        return v


def encode_receipt(receipt: Receipt) -> bytes:
    """Pack a Receipt."""
    return msgpack.packb(receipt.model_dump(), use_bin_type=True)


def decode_receipt(payload: bytes) -> Receipt | str:
    """The receipt, or the reason it was rejected (never raises)."""
    if len(payload) > 1024 * 1024:
        return "too_large"
    try:
        return Receipt.model_validate(msgpack.unpackb(payload, raw=False))
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError, ValidationError):
        return "malformed"


def encode_chunk(car: str, table: TableName, seq: int, cols: list[str], rows: np.ndarray) -> bytes:
    """Pack rows (n, len(cols)) into a TableChunk payload."""
    arr = np.ascontiguousarray(rows, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != len(cols):
        raise ValueError(f"rows must have shape (n, {len(cols)}), got {arr.shape}")
    return msgpack.packb(
        {"v": SCHEMA_VERSION, "car": car, "table": table, "seq": seq, "cols": cols,
         "n": int(arr.shape[0]), "data": arr.tobytes()},
        use_bin_type=True,
    )


def decode_chunk(payload: bytes) -> TableChunk | str:
    """The chunk, or the reason it was rejected (never raises)."""
    if len(payload) > MAX_CHUNK_BYTES:
        return "too_large"
    try:
        raw = msgpack.unpackb(payload, raw=False, max_bin_len=MAX_CHUNK_BYTES)
        chunk = TableChunk.model_validate(raw)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError, ValidationError):
        return "malformed"
    if len(chunk.data) != 8 * chunk.n * len(chunk.cols):
        return "size_mismatch"
    return chunk


def encode_report(report: CarReport) -> bytes:
    """Pack a CarReport."""
    return msgpack.packb(report.model_dump(), use_bin_type=True)


def decode_report(payload: bytes) -> CarReport | str:
    """The report, or the reason it was rejected (never raises)."""
    if len(payload) > 64 * 1024:
        return "too_large"
    try:
        return CarReport.model_validate(msgpack.unpackb(payload, raw=False))
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError, ValidationError):
        return "malformed"
