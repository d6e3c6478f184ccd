"""The run clock: seconds from a shared epoch, read from the monotonic clock.

Only this file converts between wall, monotonic and run-clock time. A car reads

    t_run = (t_wall - epoch_unix_s) * (1 + drift_ppm * 1e-6) + offset_s

where t_wall is estimated as ``wall0 + (mono - mono0)``: the wall clock is read once, at
construction, and the monotonic clock thereafter, so a wall-clock step (NTP, an operator) never
makes the control loop jump. ``offset_s`` and ``drift_ppm`` model an unsynchronised car clock
(``[cars.clock]`` in scenario files); both default to a perfect clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

__all__ = ["RunClock"]


class RunClock:
    """Run-clock seconds since a shared epoch, with an optional offset and drift.

    Parameters
    ----------
    epoch_unix_s
        The run's t = 0 as UNIX time (s), from the launcher's start message.
    offset_s
        Constant offset (s) added to the run clock.
    drift_ppm
        Rate error (parts per million): the run clock runs ``1 + drift_ppm 1e-6`` times as fast
        as the wall clock. Must be > -1e6.
    wall_fn, mono_fn
        Wall clock (UNIX s) and monotonic clock (s); injected for tests.
    """

    __slots__ = ("epoch_unix_s", "offset_s", "drift_ppm", "_mono_fn", "_mono0", "_base", "_k")

    def __init__(
        self,
        epoch_unix_s: float,
        offset_s: float = 0.0,
        drift_ppm: float = 0.0,
        wall_fn: Callable[[], float] = time.time,
        mono_fn: Callable[[], float] = time.monotonic,
    ) -> None:
        for name, v in (("epoch_unix_s", epoch_unix_s), ("offset_s", offset_s),
                        ("drift_ppm", drift_ppm)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if not drift_ppm > -1e6:
            raise ValueError(f"drift_ppm must be > -1e6 (the clock must advance), got {drift_ppm}")
        self.epoch_unix_s = float(epoch_unix_s)
        self.offset_s = float(offset_s)
        self.drift_ppm = float(drift_ppm)
        self._mono_fn = mono_fn
        # Anchor: read mono on both sides of the wall read and take the midpoint.
        m_a = float(mono_fn())
        wall0 = float(wall_fn())
        m_b = float(mono_fn())
        self._mono0 = 0.5 * (m_a + m_b)
        self._base = wall0 - self.epoch_unix_s  # wall seconds since epoch at mono0 (small)
        self._k = 1.0 + self.drift_ppm * 1e-6

    def now(self) -> float:
        """Current run-clock time (s)."""
        return ((self._mono_fn() - self._mono0) + self._base) * self._k + self.offset_s

    def from_mono(self, t_mono_s: float) -> float:
        """Run-clock time (s) at monotonic time ``t_mono_s`` (s)."""
        return ((t_mono_s - self._mono0) + self._base) * self._k + self.offset_s

    def to_mono(self, t_run_s: float) -> float:
        """Monotonic time (s) at which the run clock reads ``t_run_s`` (for absolute deadlines).

        ``time.sleep(max(0.0, clock.to_mono(t) - time.monotonic()))`` sleeps until run time t.
        """
        return (t_run_s - self.offset_s) / self._k - self._base + self._mono0

    def seconds_until(self, t_run_s: float) -> float:
        """Monotonic seconds from now until the run clock reads ``t_run_s`` (negative: past)."""
        return self.to_mono(t_run_s) - self._mono_fn()

    def __repr__(self) -> str:
        return (
            f"RunClock(epoch_unix_s={self.epoch_unix_s!r}, offset_s={self.offset_s!r}, "
            f"drift_ppm={self.drift_ppm!r})"
        )
