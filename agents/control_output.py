"""What a controller returns each control tick, and the guard counters of a car.

Only this module owns :class:`ControlOutput` and :class:`GuardCounters`; the leader's and the
follower's runtime (``agents/leader.py``, ``agents/follower.py``) both return a ``ControlOutput``
built from their law's output and count the guards it flags in a ``GuardCounters``.

``mode`` is an ``int`` so it goes straight into the telemetry column ``mode``:
``MODE_TRACK`` = 0, ``MODE_STALE`` = 1, ``MODE_REST`` = 2, ``MODE_DIVERGED`` = 3 (the car left
its envelope, ``agents.config.DivergenceOptions``, and is braked to rest; latched).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

MODE_TRACK = 0
MODE_STALE = 1
MODE_REST = 2
MODE_DIVERGED = 3
MODE_NAMES: dict[int, str] = {MODE_TRACK: "track", MODE_STALE: "stale", MODE_REST: "rest",
                              MODE_DIVERGED: "diverged"}


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One tick of a controller's output.

    Attributes
    ----------
    u : np.ndarray, shape (2,)
        Commanded input (a, w): a = v' in m/s^2, w in rad/s. Held over the tick (ZOH).
    e_hat : np.ndarray, shape (2,)
        Observer row e1 (x, y), m: estimated position (leader, observer on position) or estimated
        tracking error (leader on tracking error, follower).
    e2_hat : np.ndarray, shape (2,)
        Observer row e2 (x, y), m/s.
    z1 : np.ndarray, shape (2,)
        Observer row z1 (x, y), m/s^2: the disturbance estimate.
    ref_p : np.ndarray, shape (2,)
        Reference position used this tick, m (p* for the leader, p_{k-1}(t - T) for a follower).
    ref_dp : np.ndarray, shape (2,)
        Reference velocity used this tick, m/s.
    c : float
        Clutch value in [0, 1].
    mode : int
        0 track, 1 stale, 2 rest.
    guard_s_min : bool
        The speed used to build M was raised to s_min this tick.
    guard_reversal : bool
        The commanded motion would have reversed the car this tick.
    shifted : bool
        The runtime's catch-up shifted the reference the law tracked (``agents/outage.py``).
    extra : tuple of float
        The values of the law's own telemetry columns (``agents.controller.Controller.columns``).

    Whether a plant limit acted is the plant's to say (`agents.car.TickRecord.saturated`).
    """

    u: np.ndarray
    e_hat: np.ndarray
    e2_hat: np.ndarray
    z1: np.ndarray
    ref_p: np.ndarray
    ref_dp: np.ndarray
    c: float
    mode: int = MODE_TRACK
    guard_s_min: bool = False
    guard_reversal: bool = False
    shifted: bool = False
    extra: tuple[float, ...] = ()

    @property
    def a(self) -> float:
        """Commanded acceleration v', m/s^2."""
        return float(self.u[0])

    @property
    def w(self) -> float:
        """Commanded turn rate, rad/s."""
        return float(self.u[1])


@dataclass(slots=True)
class GuardCounters:
    """How many ticks each guard acted on one car (mutable, owned by its controller/car).

    Attributes
    ----------
    s_min : int
        Ticks where the speed used to build M was raised to s_min.
    reversal : int
        Ticks where the commanded motion would have reversed the car.
    saturation : int
        Ticks where an actuator or speed limit acted.
    stale_ticks : int
        Ticks in the stale mode (follower).
    rest_entries : int
        Entries into the rest mode (follower).
    resumes : int
        Returns from stale/rest to tracking (follower).
    """

    s_min: int = 0
    reversal: int = 0
    saturation: int = 0
    stale_ticks: int = 0
    rest_entries: int = 0
    resumes: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain ``dict[str, int]`` (``SimResult.guards`` format)."""
        return {k: int(v) for k, v in asdict(self).items()}


def step_input(owner: str, started: bool, dt_s: float, y_meas: np.ndarray) -> np.ndarray:
    """The checks every controller's ``step`` makes; the measured position y as float64 (2,).

    Raises ValueError, naming ``owner``: called before start, dt_s not > 0, y not of shape (2,).
    """
    if not started:
        raise ValueError(f"{owner}.step called before start")
    if not (dt_s > 0.0):
        raise ValueError(f"{owner}.step: dt_s must be > 0, got {dt_s!r}")
    y = y_meas if type(y_meas) is np.ndarray else np.asarray(y_meas, dtype=np.float64)
    if y.shape != (2,):
        raise ValueError(f"{owner}.step: y_meas must have shape (2,)")
    return y


def elapsed_s(owner: str, t_prev: float, t_s: float) -> float:
    """t_s - t_prev, s; ValueError naming ``owner`` unless time went forward."""
    elapsed = t_s - t_prev
    if not elapsed > 0.0:
        raise ValueError(f"{owner}.step: time went from {t_prev} to {t_s}")
    return elapsed
