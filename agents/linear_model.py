"""Eq. (22), (25): the linearised one-axis follower loop, continuous and sampled-data.

Once the clutch is engaged (c = 1) and the car moves forward, the follower law puts
b = [M(v_hat) u]_axis = a on each axis, so one axis of the loop is, with r(t) = p_{k-1}(t - T)
the reconstructed (here: exact) reference and e = x - r the measured error:

    x''  = a                                          plant in flat coordinates (s^2)
    xi'  = (A - L C) xi + B a + L e                    GPI observer (25), xi = (e1, e2, z1..zp)
    a    = -z1 - k1 e2_hat - k0 e                      control law (22)

H(s) = X(s) / R(s) is the transfer from the predecessor's (delayed) path to the follower's path.
The follower tracks r(t) = p_{k-1}(t - T), so the local error e = x - r on a circle of radius r0
at angular rate omega is, in steady state, |H(j omega) - 1| r0 (both axes have the same gain, a
quarter period apart, so the planar error has constant magnitude). The delay T only shifts the
reference in time and does not enter that magnitude.

Sampled-data loop (the digital controller of ``agents/follower.py``): at t_k the controller
measures e_k = x(t_k) - r(t_k), computes a_k from the observer state, holds a_k over
[t_k, t_k + dt] (zero-order hold into s^2), and advances the observer exactly with e_k and
b_k = a_k held (the same matrices as :class:`agents.observer.GPIObserver`). Its transfer is
H_d(z) at z = exp(j omega dt), and the error at the sampling instants is |H_d - 1| r0.

z = 0 variant (``use_disturbance = False``): the observer has no disturbance states (p = 0, the
same design family, e.g. (s + 20)^2) and the law is a = -k1 e2_hat - k0 e. See
``agents/follower.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from agents.config import CarConfig
from agents.gains import controller_gains, observer_gains
from agents.observer import GPIObserver


@dataclass(frozen=True, slots=True)
class LoopGains:
    """Gains of the one-axis follower loop.

    Attributes
    ----------
    l : np.ndarray, shape (n + p,)
        Observer gains l_0..l_{n+p-1} (``agents.gains.observer_gains``); p = 0 is the z = 0 loop.
    k0 : float
        Position gain, 1/s^2.
    k1 : float
        Velocity gain, 1/s.
    """

    l: np.ndarray
    k0: float
    k1: float

    @property
    def p(self) -> int:
        """Number of disturbance states (0: the z = 0 loop)."""
        return int(np.asarray(self.l).size) - 2


def loop_gains(cfg: CarConfig, use_disturbance: bool | None = None) -> LoopGains:
    """The loop gains of a follower's configuration.

    Parameters
    ----------
    cfg : CarConfig
        The follower's configuration (observer and controller designs).
    use_disturbance : bool or None
        None: ``cfg.follower.use_disturbance``. False gives the z = 0 loop (observer order
        p = 0 from the same design, as ``FollowerController`` builds it).

    Returns
    -------
    LoopGains
    """
    use = cfg.follower.use_disturbance if use_disturbance is None else bool(use_disturbance)
    design = cfg.observer if use else replace(cfg.observer, disturbance_order=0, poles=None)
    k0, k1 = controller_gains(cfg.controller)
    return LoopGains(l=observer_gains(design, n=2), k0=k0, k1=k1)


def _check_gains(gains: LoopGains) -> np.ndarray:
    l = np.asarray(gains.l, dtype=np.float64).reshape(-1)  # noqa: E741
    if l.size < 2:
        raise ValueError(f"LoopGains.l needs at least n = 2 gains, got {l.size}")
    for name, v in (("k0", gains.k0), ("k1", gains.k1)):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"LoopGains.{name} must be finite and > 0, got {v!r}")
    return l


def _law_row(N: int, p: int, k0: float, k1: float) -> tuple[np.ndarray, float]:
    """a = K_xi xi + K_e e with K_xi selecting -z1 - k1 e2_hat."""
    k_xi = np.zeros(N)
    k_xi[1] = -k1
    if p >= 1:
        k_xi[2] = -1.0
    return k_xi, -k0


def _closed_loop(
    gains: LoopGains,
    plant: np.ndarray,
    plant_b: np.ndarray,
    observer: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Close the loop a = k_e (x - r) + k_xi xi around plant (x, x') and observer xi.

    ``plant``, ``plant_b``: (x, x') <- plant (x, x') + plant_b a (2 x 2, 2); ``observer``:
    (M, G_b, G_y) with xi <- M xi + G_b a + G_y e, e = x - r (continuous: A - L C, B, L;
    sampled: the observer's exact discretisation). Returns (A, B, C) of the state (x, x', xi).
    """
    M, g_b, g_y = observer
    N = M.shape[0]
    k_xi, k_e = _law_row(N, N - 2, gains.k0, gains.k1)  # p = N - n, n = 2
    a_row = np.zeros(N + 2)
    a_row[0] = k_e
    a_row[2:] = k_xi
    a_r = -k_e
    b_a = np.concatenate([plant_b, g_b])  # where a enters
    A = np.zeros((N + 2, N + 2))
    A[:2, :2] = plant
    A[2:, 2:] = M
    A += np.outer(b_a, a_row)
    B = b_a * a_r
    A[2:, 0] += g_y  # G_y e = G_y (x - r)
    B[2:] -= g_y
    C = np.zeros(N + 2)
    C[0] = 1.0
    return A, B, C


def continuous_state_space(gains: LoopGains) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed loop x' = A x + B r, output x_F = C x, state (x, x', xi).

    Parameters
    ----------
    gains : LoopGains

    Returns
    -------
    A : np.ndarray, shape (N + 2, N + 2)
    B : np.ndarray, shape (N + 2,)
    C : np.ndarray, shape (N + 2,)
    """
    obs = GPIObserver(_check_gains(gains), n=2, axes=1)
    plant = np.array([[0.0, 1.0], [0.0, 0.0]])  # x'' = a
    return _closed_loop(gains, plant, np.array([0.0, 1.0]), (obs.A_err, obs.B, obs.L))


def sampled_state_space(
    gains: LoopGains, dt_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sampled-data closed loop X_{k+1} = Ad X_k + Bd r_k, x_F(t_k) = C X_k, X = (x, x', xi).

    The input a_k is held over [t_k, t_k + dt] into s^2 (exact ZOH); the observer is advanced
    with :meth:`GPIObserver.discrete_matrices` (the code's own exact discretisation) with
    e_k = x_k - r_k and b_k = a_k held.

    Parameters
    ----------
    gains : LoopGains
    dt_s : float
        Control period, s (> 0).

    Returns
    -------
    Ad : np.ndarray, shape (N + 2, N + 2)
    Bd : np.ndarray, shape (N + 2,)
    C : np.ndarray, shape (N + 2,)
    """
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"sampled_state_space: dt_s must be finite and > 0, got {dt_s!r}")
    obs = GPIObserver(_check_gains(gains), n=2, axes=1)
    h = float(dt_s)
    # plant: x+ = x + h x' + h^2/2 a, x'+ = x' + h a
    plant = np.array([[1.0, h], [0.0, 1.0]])
    return _closed_loop(gains, plant, np.array([0.5 * h * h, h]), obs.discrete_matrices(h))


def sampled_state_space_inputs(
    gains: LoopGains, dt_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The sampled-data loop with the acceleration feed-forward as a second input.

    X_{k+1} = Ad X_k + Br r_k + Ba f_k, x_F(t_k) = C X_k: ``sampled_state_space`` plus f_k, the
    feed-forward p''_{k-1}(t_k - T) of ``FollowerOptions.feedforward = "reference_acceleration"``,
    added to the held input (a_k = law + f_k) but not to the observer's b_k (the law part only,
    as in ``agents/follower.py``).

    Returns
    -------
    Ad : np.ndarray, shape (N + 2, N + 2)
    Br, Ba : np.ndarray, shape (N + 2,)
    C : np.ndarray, shape (N + 2,)
    """
    Ad, Br, C = sampled_state_space(gains, dt_s)
    h = float(dt_s)
    Ba = np.zeros_like(Br)
    Ba[0] = 0.5 * h * h
    Ba[1] = h
    return Ad, Br, Ba, C


def _tf(A: np.ndarray, B: np.ndarray, C: np.ndarray, s: complex) -> complex:
    m = A.shape[0]
    x = np.linalg.solve(s * np.eye(m, dtype=complex) - A, B.astype(complex))
    return complex(C @ x)


def H_continuous(gains: LoopGains, omega_radps: float) -> complex:
    """H(j omega) of the continuous linearised loop (follower path / reference path).

    Parameters
    ----------
    gains : LoopGains
    omega_radps : float
        Angular frequency, rad/s.

    Returns
    -------
    complex
    """
    A, B, C = continuous_state_space(gains)
    return _tf(A, B, C, 1j * float(omega_radps))


def H_sampled(gains: LoopGains, omega_radps: float, dt_s: float) -> complex:
    """H_d(exp(j omega dt)) of the sampled-data loop, at the sampling instants.

    Parameters
    ----------
    gains : LoopGains
    omega_radps : float
        Angular frequency, rad/s (below the Nyquist rate pi / dt).
    dt_s : float
        Control period, s.

    Returns
    -------
    complex
    """
    if abs(omega_radps) * dt_s >= math.pi:
        raise ValueError(f"H_sampled: omega = {omega_radps} is above Nyquist for dt = {dt_s}")
    Ad, Bd, C = sampled_state_space(gains, dt_s)
    return _tf(Ad, Bd, C, complex(np.exp(1j * float(omega_radps) * float(dt_s))))


def closed_loop_poles(gains: LoopGains, dt_s: float | None = None) -> np.ndarray:
    """Eigenvalues of the closed loop: continuous (rad/s) or, with dt_s, discrete (|z| < 1).

    Returns
    -------
    np.ndarray, complex, shape (N + 2,)
    """
    if dt_s is None:
        return np.linalg.eigvals(continuous_state_space(gains)[0])
    return np.linalg.eigvals(sampled_state_space(gains, dt_s)[0])


def predicted_circle_error(
    radius_m: float,
    omega_radps: float,
    delay_s: float,
    gains: LoopGains,
    dt_s: float | None = None,
) -> float:
    """Steady local error |p_F(t) - p_{k-1}(t - T)| of a follower whose predecessor's path is a
    circle, m: |H(j omega) - 1| r (continuous, ``dt_s`` None) or |H_d(e^{j omega dt}) - 1| r
    at the sampling instants (sampled-data loop, exact reconstruction of p_{k-1}(t - T)).

    Parameters
    ----------
    radius_m : float
        Circle radius r, m (>= 0).
    omega_radps : float
        Angular rate on the circle, rad/s.
    delay_s : float
        T, s (>= 0). The follower tracks the delayed path, so T shifts the reference in time
        only and does not change the local error's magnitude; it is validated, not used.
    gains : LoopGains
        ``loop_gains(cfg)``; p = 0 gains give the z = 0 loop.
    dt_s : float or None
        Control period, s; None for the continuous design.

    Returns
    -------
    float
        Predicted steady local error, m.
    """
    if not (math.isfinite(radius_m) and radius_m >= 0.0):
        raise ValueError(f"radius_m must be finite and >= 0, got {radius_m!r}")
    if not math.isfinite(omega_radps):
        raise ValueError(f"omega_radps must be finite, got {omega_radps!r}")
    if not (math.isfinite(delay_s) and delay_s >= 0.0):
        raise ValueError(f"delay_s must be finite and >= 0, got {delay_s!r}")
    if dt_s is None:
        h = H_continuous(gains, omega_radps)
    else:
        h = H_sampled(gains, omega_radps, dt_s)
    return abs(h - 1.0) * float(radius_m)
