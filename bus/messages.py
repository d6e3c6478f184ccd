"""Bus messages (pydantic schemas), their msgpack wire format, and decoders that never raise.

Only this file owns the wire format of the bus's own messages: pose samples and control. What a
car reports on its status and telemetry keys (progress reports, recorded table chunks) is
owned by `formation.process.telemetry`, which shares this file's ``SCHEMA_VERSION``.

Wire format (schema version 1; pose samples version 2)
------------------------------------------------------
Every message is one msgpack array: a one-letter tag, the schema version, then the model's
fields in declaration order (``WIRE_FIELDS``); floats are float64, ``None`` is nil::

    PoseSample  ["P", 2, car_id: str, incarnation: int, seq: int, t_source_s: float,
                 x_m: float, y_m: float]
                (version 1, still decoded: ["P", 1, car_id, seq, t_source_s, x_m, y_m], read
                as incarnation 0)
    Control     ["C", 1, kind: str, run_id: str, epoch_unix_s: float | nil,
                 t_start_s: float | nil]

A pose sample for car id ``car1`` is 37 bytes in version 1 and 38-46 in version 2 (the
incarnation, an int of 1-9 bytes). The incarnation names one run of the publishing process: a
restarted process publishes a larger one (``new_incarnation()``: its start time in
microseconds), so a follower can tell its samples from the previous process's, whose sequence
numbers restarted (``agents/delayed_reference.py`` handles the switch).

A decoder accepts an int where a float is expected (msgpack may carry 0 as an int) but never a
bool for a number, a float for an int, or a string for a number. A reader rejects any version it
does not know (``schema_version``) before it looks at the fields, so a later version may change
them freely; pose decoders know ``POSE_SCHEMA_VERSIONS`` = (1, 2).

Decoding
--------
``decode_pose`` runs for every received sample (up to 1 kHz per link): it checks the unpacked
array by hand (about twice as fast as ``PoseSample.model_validate``) and is tested to agree with
the same decision made through the pydantic model (tests/test_messages.py), which stays the
documented schema. It returns a ``PoseSample`` or a ``Rejection`` and never raises. When
several checks fail the reason is the first of: ``too_large``, ``not_msgpack`` / ``truncated`` /
``too_deep``, ``wrong_type`` / ``wrong_message`` / ``schema_version`` (header, in that order),
``wrong_type`` (any field), ``car_id``, ``non_finite``, ``out_of_range``, ``invalid``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from functools import lru_cache
from typing import Any, Final, Literal, TypeVar

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bus.keys import ID_PATTERN

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "POSE_SCHEMA_VERSION",
    "POSE_SCHEMA_VERSIONS",
    "SCHEMA_VERSION",
    "TAGS",
    "WIRE_FIELDS",
    "Control",
    "PoseSample",
    "RejectReason",
    "Rejection",
    "RejectionCounter",
    "decode",
    "decode_pose",
    "encode",
    "new_incarnation",
]

SCHEMA_VERSION: Final = 1  # control, and formation.process.telemetry's status and telemetry
POSE_SCHEMA_VERSION: Final = 2  # pose samples (2: with the incarnation)
POSE_SCHEMA_VERSIONS = (1, 2)  # pose versions the decoders accept
MAX_PAYLOAD_BYTES = 1024  # larger payloads are rejected unparsed ("too_large")
POS_LIMIT_M = 1e6  # |x_m|, |y_m| bound
TIME_LIMIT_S = 1e9  # |t| bound on any run-clock time in a message (about 31 years)
SEQ_LIMIT = 2**63  # seq < 2^63

_ID = f"^{ID_PATTERN.pattern}$"  # pydantic patterns search; anchor them
_CONFIG = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

# --------------------------------------------------------------------------- schemas


class PoseSample(BaseModel):
    """One measured position of a car, stamped with the publisher's run-clock time.

    Carries no velocity, heading or input: a follower reconstructs what it needs from the
    positions (the paper's setting).
    """

    model_config = _CONFIG
    schema_version: Literal[1, 2] = POSE_SCHEMA_VERSION
    car_id: str = Field(pattern=_ID, max_length=64, description="publishing car")
    incarnation: int = Field(
        0, ge=0, lt=SEQ_LIMIT, description="run of the publishing process (larger: newer)"
    )
    seq: int = Field(ge=0, lt=SEQ_LIMIT, description="per-incarnation sample counter, from 0")
    t_source_s: float = Field(
        ge=-TIME_LIMIT_S, le=TIME_LIMIT_S, description="run-clock time of the measurement (s)"
    )
    x_m: float = Field(ge=-POS_LIMIT_M, le=POS_LIMIT_M, description="measured x (m)")
    y_m: float = Field(ge=-POS_LIMIT_M, le=POS_LIMIT_M, description="measured y (m)")


class Control(BaseModel):
    """Launcher command to every car of a run.

    ``start`` carries the shared epoch (UNIX s) that defines run-clock t = 0, and optionally
    ``t_start_s``, the run-clock time (s) at which control starts.
    """

    model_config = _CONFIG
    schema_version: Literal[1] = SCHEMA_VERSION
    kind: Literal["start", "stop"] = Field(description="command")
    run_id: str = Field(pattern=_ID, max_length=64, description="run the command is for")
    epoch_unix_s: float | None = Field(
        None, gt=0.0, le=1e11, description="UNIX time (s) of run-clock 0; required for start"
    )
    t_start_s: float | None = Field(
        None, ge=-TIME_LIMIT_S, le=TIME_LIMIT_S, description="run-clock start time (s)"
    )

    @model_validator(mode="after")
    def _start_has_epoch(self) -> Control:
        if self.kind == "start" and self.epoch_unix_s is None:
            raise ValueError("epoch_unix_s is required for kind 'start'")
        return self


Message = PoseSample | Control
M = TypeVar("M", bound=BaseModel)

TAGS: dict[type[BaseModel], str] = {PoseSample: "P", Control: "C"}  # "S", "T": retired
WIRE_FIELDS: dict[type[BaseModel], tuple[str, ...]] = {
    cls: tuple(f for f in cls.model_fields if f != "schema_version") for cls in TAGS
}
_TAG_SET = frozenset(TAGS.values())
#: Pose fields on the wire per version (version 1 has no incarnation).
POSE_WIRE_FIELDS: dict[int, tuple[str, ...]] = {
    2: WIRE_FIELDS[PoseSample],
    1: tuple(f for f in WIRE_FIELDS[PoseSample] if f != "incarnation"),
}


def new_incarnation() -> int:
    """An incarnation id for a publishing process that starts now: UNIX time in microseconds
    (a restarted process gets a larger one as long as the host's clock does not step back)."""
    return time.time_ns() // 1000


# --------------------------------------------------------------------------- rejections


class RejectReason(StrEnum):
    """Why a payload was rejected (fixed set; counted by ``RejectionCounter``)."""

    TOO_LARGE = "too_large"  # over the size limit, not parsed
    NOT_MSGPACK = "not_msgpack"  # invalid msgpack, trailing bytes, bad UTF-8, not bytes
    TRUNCATED = "truncated"  # msgpack cut short
    TOO_DEEP = "too_deep"  # nesting beyond msgpack's stack
    WRONG_TYPE = "wrong_type"  # not the expected array, or a field of the wrong type
    WRONG_MESSAGE = "wrong_message"  # a valid tag of another message
    SCHEMA_VERSION = "schema_version"  # unsupported version
    CAR_ID = "car_id"  # not the car the key belongs to
    NON_FINITE = "non_finite"  # NaN or infinity
    OUT_OF_RANGE = "out_of_range"  # a number or time outside its bounds
    INVALID = "invalid"  # any other schema violation (enum value, missing field...)


@dataclass(frozen=True, slots=True)
class Rejection:
    """A payload that was not accepted: the reason and a short detail (no payload echo)."""

    reason: RejectReason
    detail: str = ""


def _rej(reason: RejectReason, detail: str) -> Rejection:
    return Rejection(reason, detail)


class RejectionCounter:
    """Counts rejections by reason and logs them, at most once per reason per interval.

    Parameters
    ----------
    name
        Shown in the log lines (e.g. the key or link).
    log_interval_s
        Minimum time (s) between two log lines for the same reason; the line reports how many
        of that reason arrived since the previous line.
    logger
        Destination (default ``logging.getLogger("bus.messages")``), level WARNING.
    time_fn
        Clock (s) for the rate limit; injected for tests.
    """

    def __init__(
        self,
        name: str = "bus",
        log_interval_s: float = 10.0,
        logger: logging.Logger | None = None,
        time_fn: Callable[[], float] = time.monotonic,
    ) -> None:
        if not log_interval_s >= 0:
            raise ValueError(f"log_interval_s must be >= 0, got {log_interval_s}")
        self.name = name
        self.log_interval_s = float(log_interval_s)
        self.logger = logger if logger is not None else logging.getLogger("bus.messages")
        self._time_fn = time_fn
        self._counts: dict[str, int] = {}
        self._unlogged: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self.log_lines = 0

    def add(self, rejection: Rejection) -> None:
        """Count ``rejection`` and log it unless its reason was logged recently."""
        r = str(rejection.reason)
        self._counts[r] = self._counts.get(r, 0) + 1
        self._unlogged[r] = self._unlogged.get(r, 0) + 1
        now = self._time_fn()
        last = self._last_log.get(r)
        if last is None or now - last >= self.log_interval_s:
            n = self._unlogged[r]
            self._unlogged[r] = 0
            self._last_log[r] = now
            self.log_lines += 1
            self.logger.warning(
                "%s: rejected %d payload(s) as %s since the last report (total %d); last: %s",
                self.name, n, r, self._counts[r], rejection.detail,
            )

    @property
    def counts(self) -> dict[str, int]:
        """Rejections so far by reason (copy)."""
        return dict(self._counts)

    @property
    def total(self) -> int:
        """Rejections so far."""
        return sum(self._counts.values())


# --------------------------------------------------------------------------- encoding


def encode(message: BaseModel) -> bytes:
    """msgpack bytes of ``message`` (see the module docstring for the format)."""
    cls = type(message)
    tag = TAGS.get(cls)
    if tag is None:
        raise ValueError(f"no wire format for {cls.__name__}")
    if cls is PoseSample:
        m: Any = message
        pose: bytes = msgpack.packb(
            ["P", POSE_SCHEMA_VERSION, m.car_id, int(m.incarnation), int(m.seq),
             float(m.t_source_s), float(m.x_m), float(m.y_m)]
        )
        return pose
    values = [getattr(message, f) for f in WIRE_FIELDS[cls]]
    packed: bytes = msgpack.packb([tag, SCHEMA_VERSION, *values])
    return packed


# --------------------------------------------------------------------------- decoding


def _unpack(payload: Any, max_bytes: int) -> Any:
    """Unpacked object, or a Rejection (size, msgpack errors)."""
    try:
        n = len(payload)
    except TypeError:
        return _rej(RejectReason.NOT_MSGPACK, f"payload is a {type(payload).__name__}")
    if n > max_bytes:
        return _rej(RejectReason.TOO_LARGE, f"{n} bytes > {max_bytes}")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except msgpack.ExtraData:
        return _rej(RejectReason.NOT_MSGPACK, "trailing bytes")
    except msgpack.StackError:
        return _rej(RejectReason.TOO_DEEP, "nesting too deep")
    except msgpack.FormatError:
        return _rej(RejectReason.NOT_MSGPACK, "invalid msgpack")
    except UnicodeDecodeError:
        return _rej(RejectReason.NOT_MSGPACK, "invalid UTF-8 string")
    except ValueError as exc:
        text = str(exc)
        if "incomplete" in text or "exceeds max_" in text:
            return _rej(RejectReason.TRUNCATED, "truncated msgpack")
        return _rej(RejectReason.NOT_MSGPACK, "invalid msgpack")
    except Exception as exc:  # noqa: BLE001 - never raise on hostile input
        return _rej(RejectReason.NOT_MSGPACK, f"unpack failed ({type(exc).__name__})")


def _header(obj: Any, tag: str, n_fields: int | dict[int, int]) -> Rejection | None:
    """Check ``[tag, version, *fields]``; None when fine. ``n_fields``: the field count, or
    {version: field count} for a message with several accepted versions (pose)."""
    if type(obj) is not list or len(obj) < 2:
        return _rej(RejectReason.WRONG_TYPE, f"not a message array ({type(obj).__name__})")
    t = obj[0]
    if t != tag or type(t) is not str:
        if type(t) is str and t in _TAG_SET:
            return _rej(RejectReason.WRONG_MESSAGE, f"message tag {t!r}, expected {tag!r}")
        return _rej(RejectReason.WRONG_TYPE, "unknown message tag")
    v = obj[1]
    if type(v) is not int:
        return _rej(RejectReason.WRONG_TYPE, f"schema_version is a {type(v).__name__}")
    if isinstance(n_fields, dict):
        if v not in n_fields:
            return _rej(RejectReason.SCHEMA_VERSION,
                        f"schema_version {v}, expected one of {sorted(n_fields)}")
        n_fields = n_fields[v]
    elif v != SCHEMA_VERSION:
        return _rej(RejectReason.SCHEMA_VERSION, f"schema_version {v}, expected {SCHEMA_VERSION}")
    if len(obj) != n_fields + 2:
        return _rej(RejectReason.WRONG_TYPE, f"{len(obj) - 2} fields, expected {n_fields}")
    return None


@lru_cache(maxsize=256)
def _valid_id(s: str) -> bool:
    return ID_PATTERN.fullmatch(s) is not None


_POSE_FIELDS = WIRE_FIELDS[PoseSample]
_WIRE_POSE_FIELDS = frozenset(WIRE_FIELDS[PoseSample])  # fields_set as if validated
_new = object.__new__
_set = object.__setattr__


_POSE_COUNTS = {v: len(f) for v, f in POSE_WIRE_FIELDS.items()}


def _pose_unchecked(
    version: int, car_id: str, inc: int, seq: int, t: float, x: float, y: float
) -> PoseSample:
    """A PoseSample from values already checked against the schema (what model_construct
    does, without its overhead)."""
    obj = _new(PoseSample)
    _set(obj, "__dict__", {
        "schema_version": version, "car_id": car_id, "incarnation": inc, "seq": seq,
        "t_source_s": t, "x_m": x, "y_m": y,
    })
    _set(obj, "__pydantic_fields_set__", set(_WIRE_POSE_FIELDS))
    _set(obj, "__pydantic_extra__", None)
    _set(obj, "__pydantic_private__", None)
    return obj


def _window(t: float, t_min_s: float | None, t_max_s: float | None) -> Rejection | None:
    if t_min_s is not None and not t >= t_min_s:
        return _rej(RejectReason.OUT_OF_RANGE, f"t_source_s {t!r} < t_min_s {t_min_s!r}")
    if t_max_s is not None and not t <= t_max_s:
        return _rej(RejectReason.OUT_OF_RANGE, f"t_source_s {t!r} > t_max_s {t_max_s!r}")
    return None


def decode_pose(
    payload: bytes,
    expected_car_id: str,
    t_min_s: float | None = None,
    t_max_s: float | None = None,
) -> PoseSample | Rejection:
    """Decode one pose payload received on ``expected_car_id``'s key; never raises.

    Parameters
    ----------
    payload
        The received bytes (any bytes-like object).
    expected_car_id
        The car whose key the payload came on; any other ``car_id`` is rejected.
    t_min_s, t_max_s
        Accepted window (s, run clock) for ``t_source_s``, inclusive; None: unbounded (the
        schema's +-1e9 s still applies).

    Returns
    -------
    PoseSample | Rejection
        The sample, or why it was rejected (reasons in the module docstring's order).
    """
    obj = _unpack(payload, MAX_PAYLOAD_BYTES)
    if type(obj) is Rejection:
        return obj
    bad = _header(obj, "P", _POSE_COUNTS)
    if bad is not None:
        return bad
    if obj[1] == 1:
        _, version, car, seq, t, x, y = obj
        inc = 0
    else:
        _, version, car, inc, seq, t, x, y = obj
    # Types of every field first (int accepted for a float; bool never a number).
    if type(car) is not str:
        return _rej(RejectReason.WRONG_TYPE, f"car_id is a {type(car).__name__}")
    if type(inc) is not int:
        return _rej(RejectReason.WRONG_TYPE, f"incarnation is a {type(inc).__name__}")
    if type(seq) is not int:
        return _rej(RejectReason.WRONG_TYPE, f"seq is a {type(seq).__name__}")
    tt, tx, ty = type(t), type(x), type(y)
    if not (tt is float or tt is int) or not (tx is float or tx is int) or not (
        ty is float or ty is int
    ):
        return _rej(RejectReason.WRONG_TYPE, "t_source_s, x_m and y_m must be numbers")
    if car != expected_car_id or not _valid_id(car):
        return _rej(RejectReason.CAR_ID, f"car_id {car[:64]!r}, expected {expected_car_id!r}")
    t, x, y = float(t), float(x), float(y)
    if not (math.isfinite(t) and math.isfinite(x) and math.isfinite(y)):
        return _rej(RejectReason.NON_FINITE, "NaN or infinite value")
    if not 0 <= seq < SEQ_LIMIT:
        return _rej(RejectReason.OUT_OF_RANGE, f"seq {seq} outside [0, 2^63)")
    if not 0 <= inc < SEQ_LIMIT:
        return _rej(RejectReason.OUT_OF_RANGE, f"incarnation {inc} outside [0, 2^63)")
    if not (-TIME_LIMIT_S <= t <= TIME_LIMIT_S):
        return _rej(RejectReason.OUT_OF_RANGE, f"t_source_s {t!r} beyond +-{TIME_LIMIT_S:g}")
    if not (-POS_LIMIT_M <= x <= POS_LIMIT_M and -POS_LIMIT_M <= y <= POS_LIMIT_M):
        return _rej(RejectReason.OUT_OF_RANGE, "position beyond +-1e6 m")
    bad = _window(t, t_min_s, t_max_s)
    if bad is not None:
        return bad
    return _pose_unchecked(version, car, inc, seq, t, x, y)


_TYPE_ERRORS = frozenset({
    "int_type", "float_type", "string_type", "bool_type", "none_required", "model_type",
    "dict_type", "list_type", "bytes_type", "int_from_float", "literal_error_type",
})
_RANGE_ERRORS = frozenset({
    "greater_than", "greater_than_equal", "less_than", "less_than_equal", "string_too_long",
    "string_too_short",
})
_PRIORITY = (
    RejectReason.WRONG_TYPE, RejectReason.CAR_ID, RejectReason.NON_FINITE,
    RejectReason.OUT_OF_RANGE, RejectReason.INVALID,
)


def _classify(
    exc: ValidationError, car_field: bool, car_mismatch: str | None = None
) -> Rejection:
    """The highest-priority reason among a ValidationError's errors (and a car mismatch)."""
    found: dict[RejectReason, str] = {}
    if car_mismatch is not None:
        found[RejectReason.CAR_ID] = car_mismatch
    for err in exc.errors(include_url=False, include_input=False):
        typ = err["type"]
        loc = err["loc"][0] if err["loc"] else ""
        if typ in _TYPE_ERRORS or typ.endswith("_type"):
            reason = RejectReason.WRONG_TYPE
        elif car_field and loc == "car_id":
            reason = RejectReason.CAR_ID
        elif typ == "finite_number":
            reason = RejectReason.NON_FINITE
        elif typ in _RANGE_ERRORS:
            reason = RejectReason.OUT_OF_RANGE
        else:
            reason = RejectReason.INVALID
        found.setdefault(reason, f"{loc}: {err['msg']}")
    for reason in _PRIORITY:
        if reason in found:
            return _rej(reason, found[reason])
    return _rej(RejectReason.INVALID, "invalid")


def _validated(obj: list[Any], cls: type[M]) -> M | ValidationError | Rejection:
    fields = POSE_WIRE_FIELDS[obj[1]] if cls is PoseSample else WIRE_FIELDS[cls]
    data = dict(zip(fields, obj[2:], strict=True))
    if cls is PoseSample:
        data["schema_version"] = obj[1]
    try:
        return cls.model_validate(data, strict=True)
    except ValidationError as exc:
        return exc
    except Exception as exc:  # noqa: BLE001 - never raise on hostile input
        return _rej(RejectReason.INVALID, f"validation failed ({type(exc).__name__})")


def decode(payload: bytes, model: type[M], max_bytes: int = MAX_PAYLOAD_BYTES) -> M | Rejection:
    """Decode a payload as ``model`` (one of ``TAGS``), through pydantic (strict); never raises.

    Parameters
    ----------
    payload
        The received bytes.
    model
        ``PoseSample`` or ``Control``.
    max_bytes
        Size limit; larger payloads are rejected unparsed (``too_large``).
    """
    tag = TAGS.get(model)
    if tag is None:
        return _rej(RejectReason.WRONG_MESSAGE, f"no wire format for {model!r}")
    obj = _unpack(payload, max_bytes)
    if type(obj) is Rejection:
        return obj
    bad = _header(obj, tag, _POSE_COUNTS if model is PoseSample
                  else len(WIRE_FIELDS[model]))
    if bad is not None:
        return bad
    res = _validated(obj, model)
    if type(res) is Rejection:
        return res
    if isinstance(res, ValidationError):
        return _classify(res, car_field=False)
    return res
