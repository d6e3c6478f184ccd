"""The car: a unicycle with a first-order speed extension, its limits, sensor and pre-roll.

    x' = v cos(theta),  y' = v sin(theta),  theta' = w,  v' = a        state (x, y, theta, v)

The input u = (a, w) is held over each control tick (zero-order hold) and the state is
integrated with fixed-step classical RK4 (``substeps`` steps per tick). The system is not stiff,
so RK4 at 1 ms is accurate to round-off for these trajectories.
"""

from __future__ import annotations

import math

import numpy as np

from agents.config import ActuatorLimits, InitialState, SimConfig

OFFSET_M = (0.3, -0.3)  # docs/equations.md: follower offset from p_{k-1}(-T), times s_k
HEADING_OFFSET_RAD = 0.3  # docs/equations.md: heading theta_{k-1}(0) - 0.3 s_k
FOLLOWER_SPEED_MPS = 0.32  # docs/equations.md: follower initial speed


def unicycle_rhs(state: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Right-hand side of the unicycle with speed extension.

    Parameters
    ----------
    state : np.ndarray, shape (4,)
        (x m, y m, theta rad, v m/s).
    u : np.ndarray, shape (2,)
        (a m/s^2, w rad/s).

    Returns
    -------
    np.ndarray, shape (4,)
        (x', y', theta', v').
    """
    theta, v = float(state[2]), float(state[3])
    return np.array([v * math.cos(theta), v * math.sin(theta), float(u[1]), float(u[0])])


def rk4_step(state: np.ndarray, u: np.ndarray, dt_s: float, substeps: int = 1) -> np.ndarray:
    """Integrate over dt with u held, using ``substeps`` classical RK4 steps.

    Parameters
    ----------
    state : np.ndarray, shape (4,)
    u : np.ndarray, shape (2,)
    dt_s : float
        Interval, s (>= 0).
    substeps : int
        RK4 steps in the interval (>= 1).

    Returns
    -------
    np.ndarray, shape (4,)
    """
    if not (dt_s >= 0.0 and math.isfinite(dt_s)):
        raise ValueError(f"rk4_step: dt_s must be finite and >= 0, got {dt_s!r}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"rk4_step: substeps must be an integer >= 1, got {substeps!r}")
    # plain floats (tolist: the same values, without a numpy scalar per element)
    a, w = u.tolist() if type(u) is np.ndarray else (float(u[0]), float(u[1]))
    x, y, th, v = state.tolist() if type(state) is np.ndarray else (float(q) for q in state)
    h = dt_s / int(substeps)
    for _ in range(int(substeps)):
        # Scalar RK4 (faster than array arithmetic for a 4-state system).
        k1x, k1y = v * math.cos(th), v * math.sin(th)
        th2, v2 = th + 0.5 * h * w, v + 0.5 * h * a
        k2x, k2y = v2 * math.cos(th2), v2 * math.sin(th2)
        k3x, k3y = k2x, k2y  # theta and v are linear in time: stage 3 equals stage 2
        th4, v4 = th + h * w, v + h * a
        k4x, k4y = v4 * math.cos(th4), v4 * math.sin(th4)
        x += h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        y += h / 6.0 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y)
        th = th4
        v = v4
    return np.array([x, y, th, v])


def _initial_vector(initial: InitialState) -> np.ndarray:
    vec = np.array([initial.x_m, initial.y_m, initial.theta_rad, initial.v_mps], dtype=float)
    if not np.all(np.isfinite(vec)):
        raise ValueError(f"initial state must be finite, got {initial}")
    return vec


def check_initial_speed(initial: InitialState, limits: ActuatorLimits) -> None:
    """Raise ValueError unless the initial speed lies within [v_min_mps, v_max_mps].

    The limits themselves are checked by `ActuatorLimits` when it is built (their declaration).
    """
    v = initial.v_mps
    if limits.v_min_mps is not None and v < limits.v_min_mps:
        raise ValueError(f"initial speed {v} below v_min_mps {limits.v_min_mps}")
    if limits.v_max_mps is not None and v > limits.v_max_mps:
        raise ValueError(f"initial speed {v} above v_max_mps {limits.v_max_mps}")


class Plant:
    """The car's hidden true state, advanced with its actuator limits.

    Limits, applied in :meth:`advance` in this order (each counted once per tick in
    ``saturations`` when any acts):

    1. |w| <= w_max, |a| <= a_max (clipping).
    2. Speed floor and ceiling: a is held over the tick, so v is linear in time within it and
       v(t_k + dt) = v + a dt bounds v over the whole tick. a is clamped to
       [(v_min - v)/dt, (v_max - v)/dt] so v never crosses the floor or the ceiling inside the
       integration (the floor and ceiling win over a_max). After integration v is clamped to
       [v_min, v_max] to remove round-off.

    Parameters
    ----------
    initial : InitialState
        State at t = 0; its speed must lie within [v_min, v_max].
    limits : ActuatorLimits
    """

    def __init__(self, initial: InitialState, limits: ActuatorLimits | None = None) -> None:
        self.limits = limits if limits is not None else ActuatorLimits()
        self._state = _initial_vector(initial)
        check_initial_speed(initial, self.limits)
        self.saturations = 0
        self.last_applied = np.zeros(2)

    @property
    def state(self) -> np.ndarray:
        """True state (x m, y m, theta rad, v m/s), shape (4,), a copy."""
        return self._state.copy()

    @property
    def position(self) -> np.ndarray:
        """True position (x, y), m, shape (2,), a copy."""
        return self._state[:2].copy()

    def limit(self, u: np.ndarray, dt_s: float) -> tuple[np.ndarray, bool]:
        """The input actually applied over the next dt (see the class docstring).

        Returns
        -------
        u_applied : np.ndarray, shape (2,)
        acted : bool
        """
        a, w = u.tolist() if type(u) is np.ndarray else (float(u[0]), float(u[1]))
        if not (math.isfinite(a) and math.isfinite(w)):
            raise ValueError(f"Plant: input must be finite, got {[a, w]}")
        lim = self.limits
        a0, w0 = a, w
        if lim.w_max_radps is not None:
            w = min(max(w, -lim.w_max_radps), lim.w_max_radps)
        if lim.a_max_mps2 is not None:
            a = min(max(a, -lim.a_max_mps2), lim.a_max_mps2)
        v = float(self._state[3])
        if dt_s > 0.0:
            if lim.v_min_mps is not None and v + a * dt_s < lim.v_min_mps:
                a = (lim.v_min_mps - v) / dt_s
            if lim.v_max_mps is not None and v + a * dt_s > lim.v_max_mps:
                a = (lim.v_max_mps - v) / dt_s
        return np.array([a, w]), (a != a0 or w != w0)

    def advance(self, u: np.ndarray, dt_s: float, substeps: int = 1) -> bool:
        """Apply the limits to u, hold it over dt and integrate (RK4).

        Parameters
        ----------
        u : np.ndarray, shape (2,)
            Commanded (a m/s^2, w rad/s).
        dt_s : float
            Hold interval, s.
        substeps : int
            RK4 steps in the interval.

        Returns
        -------
        bool
            True when a limit acted this tick (also counted in ``saturations``).
        """
        u_applied, acted = self.limit(u, dt_s)
        self._state = rk4_step(self._state, u_applied, dt_s, substeps)
        lim = self.limits
        if lim.v_min_mps is not None and self._state[3] < lim.v_min_mps:
            self._state[3] = lim.v_min_mps
        if lim.v_max_mps is not None and self._state[3] > lim.v_max_mps:
            self._state[3] = lim.v_max_mps
        if acted:
            self.saturations += 1
        self.last_applied = u_applied
        return acted


def preroll_state(initial: InitialState, t_s: float) -> np.ndarray:
    """Choice 4 (flying start): state at t <= 0 on the straight pre-roll ending at ``initial``.

    Parameters
    ----------
    initial : InitialState
        State at t = 0.
    t_s : float
        Time, s (<= 0).

    Returns
    -------
    np.ndarray, shape (4,)
        (x0 + v0 cos(theta0) t, y0 + v0 sin(theta0) t, theta0, v0).
    """
    if not (t_s <= 0.0 and math.isfinite(t_s)):
        raise ValueError(f"preroll_state: t_s must be finite and <= 0, got {t_s!r}")
    x0, y0, th0, v0 = _initial_vector(initial)
    return np.array([x0 + v0 * math.cos(th0) * t_s, y0 + v0 * math.sin(th0) * t_s, th0, v0])


def sensor_rng(sim: SimConfig, car_id: str) -> np.random.Generator:
    """The sensor-noise generator of car ``car_id``: the one definition every runner uses.

    ``default_rng(SeedSequence([SimConfig.seed, CarConfig.seed, i]))`` with i the car's index in
    ``SimConfig.cars`` (the order of ``[[cars]]`` in the file, not the chain order), so a car
    draws the same noise in the one-process harness and in its own process.
    """
    ids = [c.car_id for c in sim.cars]
    if car_id not in ids:
        raise ValueError(f"sensor_rng: no car {car_id!r} in {ids}")
    i = ids.index(car_id)
    return np.random.default_rng(np.random.SeedSequence([int(sim.seed), int(sim.cars[i].seed), i]))


class PositionSensor:
    """Measured position: the true position plus Gaussian noise per axis.

    Parameters
    ----------
    noise_std_m : float
        Standard deviation per axis, m (>= 0).
    rng : np.random.Generator | None
        Source of the noise; required when noise_std_m > 0.
    """

    def __init__(self, noise_std_m: float, rng: np.random.Generator | None = None) -> None:
        if not (noise_std_m >= 0.0 and math.isfinite(noise_std_m)):
            raise ValueError(f"PositionSensor: noise_std_m must be >= 0, got {noise_std_m!r}")
        if noise_std_m > 0.0 and not isinstance(rng, np.random.Generator):
            raise ValueError("PositionSensor: a numpy Generator is required when noise_std_m > 0")
        self.noise_std_m = float(noise_std_m)
        self.rng = rng

    def measure(self, p: np.ndarray) -> np.ndarray:
        """Measured position, m, shape (2,)."""
        p = np.asarray(p, dtype=np.float64)
        if p.shape != (2,):
            raise ValueError(f"PositionSensor.measure: p must have shape (2,), got {p.shape}")
        if self.noise_std_m == 0.0 or self.rng is None:
            return p.copy()
        return p + self.rng.normal(0.0, self.noise_std_m, 2)


def offset_rule_initial(pred_initial: InitialState, delay_s: float, k: int) -> InitialState:
    """Design notes: initial state of follower k from its predecessor's.

    position p_{k-1}(-T) + s_k (0.3, -0.3) with p_{k-1}(-T) on the predecessor's straight
    pre-roll line, heading theta_{k-1}(0) - 0.3 s_k, speed 0.32 m/s; s_k = +1 for odd k,
    -1 for even k. For the paper's follower (k = 1, T = 0.5 s, leader (2.3, -0.3, pi/2 - 0.3,
    0.4)): (2.541, -0.791, 0.971, 0.32).

    Parameters
    ----------
    pred_initial : InitialState
        The predecessor's state at t = 0.
    delay_s : float
        T, s (>= 0).
    k : int
        Position of the follower in the chain (>= 1; the leader is 0).
    """
    if int(k) != k or k < 1:
        raise ValueError(f"offset_rule_initial: k must be an integer >= 1, got {k!r}")
    if not (delay_s >= 0.0 and math.isfinite(delay_s)):
        raise ValueError(f"offset_rule_initial: delay_s must be >= 0, got {delay_s!r}")
    s_k = 1.0 if int(k) % 2 == 1 else -1.0
    back = preroll_state(pred_initial, -float(delay_s))
    return InitialState(
        x_m=float(back[0] + s_k * OFFSET_M[0]),
        y_m=float(back[1] + s_k * OFFSET_M[1]),
        theta_rad=float(pred_initial.theta_rad - HEADING_OFFSET_RAD * s_k),
        v_mps=FOLLOWER_SPEED_MPS,
    )
