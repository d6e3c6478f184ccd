"""The Zenoh key space of a run: ``<prefix>/<run_id>/...``.

Only this file names keys. Every key of a run starts with ``<prefix>/<run_id>/`` and ids may not
contain ``/``, so two runs with different ids never share a key and no wildcard of one run
matches another's keys::

    <prefix>/<run_id>/control                  Control messages (launcher -> cars)
    <prefix>/<run_id>/car/<car_id>/pose        PoseSample, at the publish rate
    <prefix>/<run_id>/car/<car_id>/status      CarReport (progress, summary)
    <prefix>/<run_id>/car/<car_id>/telemetry   TableChunk (recorded tables)
    <prefix>/<run_id>/car/<car_id>/horizon     virtual clock: how far the car has published
    <prefix>/<run_id>/car/<car_id>/receipt     Receipt (recorder -> car)
    <prefix>/<run_id>/alive/<car_id>           liveliness token of a car process (and of the
                                               launcher, LAUNCHER_ID, and recorder, RECORDER_ID)

CarReport, TableChunk and Receipt are `formation.process.telemetry`'s; PoseSample and Control
`bus.messages`'.

Ids (run ids, car ids, prefix segments) are non-empty strings of ``[A-Za-z0-9_-]`` (at most 64
characters); Zenoh key-expression characters (``* $ # / ? @`` and whitespace) are refused.
"""

from __future__ import annotations

import re
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["ID_MAX_LEN", "ID_PATTERN", "LAUNCHER_ID", "RECORDER_ID", "RESERVED_IDS", "AnyRunKeys",
           "RunKeys", "new_run_id", "validate_id"]

ID_MAX_LEN = 64
ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
LAUNCHER_ID = "__launcher__"
"""Liveliness id of the launcher that supervises a run (``alive/__launcher__``)."""
RECORDER_ID = "__recorder__"
"""Liveliness id of a run's recorder (``alive/__recorder__``)."""
RESERVED_IDS = (LAUNCHER_ID, RECORDER_ID)
"""Liveliness ids that are not cars: no car may be named so."""


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a valid id, else raise ValueError naming ``what``.

    Valid: a ``str`` of 1 to 64 characters from ``[A-Za-z0-9_-]``.
    """
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a str, got {type(value).__name__}")
    if not value:
        raise ValueError(f"{what} must not be empty")
    if len(value) > ID_MAX_LEN:
        raise ValueError(f"{what} is {len(value)} characters long; at most {ID_MAX_LEN}")
    if ID_PATTERN.fullmatch(value) is None:
        bad = sorted({c for c in value if not (c.isascii() and (c.isalnum() or c in "_-"))})
        raise ValueError(
            f"{what} {value!r} may contain only letters, digits, '_' and '-'; "
            f"found {''.join(bad)!r} (key-expression characters such as * $ # / ? are refused)"
        )
    return value


def new_run_id(
    time_fn: Callable[[], float] = time.time, suffix: str | None = None
) -> str:
    """A fresh run id: UTC time and a random suffix, e.g. ``20250101-120000-3f9a1c2e``.

    Parameters
    ----------
    time_fn
        Wall clock (UNIX s); injected for tests.
    suffix
        Fixed suffix (validated); default 8 hex digits from ``secrets`` (OS entropy).
    """
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time_fn()))
    tail = secrets.token_hex(4) if suffix is None else validate_id(suffix, "suffix")
    return validate_id(f"{stamp}-{tail}", "run_id")


@dataclass(frozen=True, slots=True)
class RunKeys:
    """Every key of one run.

    Parameters
    ----------
    run_id
        The run's id (see ``new_run_id``).
    prefix
        Root of the key space: one or more id segments joined by ``/`` (default ``formation``).
    """

    run_id: str
    prefix: str = "formation"

    def __post_init__(self) -> None:
        validate_id(self.run_id, "run_id")
        if not isinstance(self.prefix, str):
            raise ValueError(f"prefix must be a str, got {type(self.prefix).__name__}")
        for seg in self.prefix.split("/"):
            validate_id(seg, f"prefix segment of {self.prefix!r}")

    @property
    def root(self) -> str:
        """``<prefix>/<run_id>``: every key of the run starts with it."""
        return f"{self.prefix}/{self.run_id}"

    def _car(self, car_id: str, leaf: str) -> str:
        return f"{self.root}/car/{validate_id(car_id, 'car_id')}/{leaf}"

    def pose(self, car_id: str) -> str:
        """Pose samples of ``car_id``."""
        return self._car(car_id, "pose")

    def status(self, car_id: str) -> str:
        """Progress and summary reports of ``car_id`` (formation.process.telemetry.CarReport)."""
        return self._car(car_id, "status")

    def telemetry(self, car_id: str) -> str:
        """Recorded table chunks of ``car_id`` (``formation.process.telemetry.TableChunk``)."""
        return self._car(car_id, "telemetry")

    def horizon(self, car_id: str) -> str:
        """Virtual-clock horizon (null messages) of ``car_id`` (formation.process.virtual_clock)."""
        return self._car(car_id, "horizon")

    def receipt(self, car_id: str) -> str:
        """The recorder's receipts of ``car_id``'s telemetry (formation.process.telemetry)."""
        return self._car(car_id, "receipt")

    def receipt_all(self) -> str:
        """Pattern matching every car's receipt key."""
        return f"{self.root}/car/*/receipt"

    def control(self) -> str:
        """Control messages of the run (start, stop)."""
        return f"{self.root}/control"

    def liveliness(self, car_id: str) -> str:
        """Liveliness token of ``car_id``'s process."""
        return f"{self.root}/alive/{validate_id(car_id, 'car_id')}"

    def liveliness_all(self) -> str:
        """Pattern matching every car's liveliness token."""
        return f"{self.root}/alive/*"

    def poses_all(self) -> str:
        """Pattern matching every car's pose key."""
        return f"{self.root}/car/*/pose"

    def status_all(self) -> str:
        """Pattern matching every car's status key."""
        return f"{self.root}/car/*/status"

    def telemetry_all(self) -> str:
        """Pattern matching every car's telemetry key."""
        return f"{self.root}/car/*/telemetry"

    def all(self) -> str:
        """Pattern matching every key of the run."""
        return f"{self.root}/**"

    def car_of(self, key: str) -> str | None:
        """The car id in a per-car key of this run (pose, status, telemetry, alive), else None."""
        if not isinstance(key, str) or not key.startswith(self.root + "/"):
            return None
        parts = key[len(self.root) + 1 :].split("/")
        if len(parts) == 3 and parts[0] == "car" and parts[2] in ("pose", "status", "telemetry"):
            car = parts[1]
        elif len(parts) == 2 and parts[0] == "alive":
            car = parts[1]
        else:
            return None
        return car if ID_PATTERN.fullmatch(car) else None


@dataclass(frozen=True, slots=True)
class AnyRunKeys(RunKeys):
    """The key names of `RunKeys` with the run id replaced by the wildcard ``*``.

    For rules that must hold for every run on a bus (the secure profile's access control), e.g.
    ``AnyRunKeys().pose("L")`` is ``formation/*/car/L/pose``.
    """

    run_id: str = "*"

    def __post_init__(self) -> None:
        if self.run_id != "*":
            raise ValueError("AnyRunKeys: run_id is always '*'")
        for seg in self.prefix.split("/"):
            validate_id(seg, f"prefix segment of {self.prefix!r}")
