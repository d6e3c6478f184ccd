"""Gains (eq. 27), the GPI observer (eq. 7) and its exact ZOH discretisation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from agents.config import ControllerDesign, ObserverDesign
from agents.gains import controller_gains, observer_gains, observer_poles
from agents.observer import GPIObserver, expm

DTS = [1.0 / 50.0, 1.0 / 1000.0, 1.0 / 2000.0]


def _augmented(obs: GPIObserver) -> np.ndarray:
    N = obs.N
    z = np.zeros((N + 2, N + 2))
    z[:N, :N] = obs.A_err
    z[:N, N] = obs.B
    z[:N, N + 1] = obs.L
    return z


def test_default_gains_are_s_plus_20_to_the_fifth() -> None:
    l = observer_gains(ObserverDesign())  # noqa: E741
    expected = np.poly(np.full(5, -20.0))[1:][::-1]  # binomial coefficients times 20^k
    np.testing.assert_allclose(l, expected, rtol=1e-14)
    np.testing.assert_allclose(l[::-1], [100.0, 4000.0, 8e4, 8e5, 3.2e6], rtol=1e-14)


def test_controller_gains() -> None:
    assert controller_gains(ControllerDesign()) == (4.0, 4.0)
    k0, k1 = controller_gains(ControllerDesign(zeta_c=0.5, wn_c_radps=3.0))
    assert (k0, k1) == pytest.approx((9.0, 3.0))
    with pytest.raises(ValueError, match="wn_c"):
        controller_gains(ControllerDesign(wn_c_radps=0.0))


@pytest.mark.parametrize(
    "design",
    [
        ObserverDesign(),
        ObserverDesign(zeta=0.6, wn_radps=15.0, p_radps=30.0),
        ObserverDesign(poles=(-5.0, -6.0 + 2.0j, -6.0 - 2.0j, -10.0, -12.0)),
    ],
)
def test_continuous_error_dynamics_have_the_design_poles(design: ObserverDesign) -> None:
    poles = observer_poles(design)
    obs = GPIObserver(observer_gains(design))
    # Repeated poles make eigenvalues ill-conditioned: compare characteristic polynomials.
    np.testing.assert_allclose(np.poly(obs.A_err), np.real(np.poly(poles)), rtol=1e-12)
    if design.poles is not None:  # distinct poles: eigenvalues are well conditioned
        got = np.sort_complex(np.linalg.eigvals(obs.A_err))
        np.testing.assert_allclose(got, np.sort_complex(poles), rtol=1e-8)


def test_generalised_factors_for_other_orders() -> None:
    # N = 4 (p = 2): the quadratic factor twice; N = 3 (p = 1): once, plus (s + p).
    p4 = observer_poles(ObserverDesign(zeta=1.0, wn_radps=3.0, disturbance_order=2))
    np.testing.assert_allclose(np.sort(p4.real), [-3.0] * 4)
    p3 = observer_poles(ObserverDesign(zeta=1.0, wn_radps=3.0, p_radps=7.0, disturbance_order=1))
    np.testing.assert_allclose(np.sort(p3.real), [-7.0, -3.0, -3.0])


@pytest.mark.parametrize(
    ("poles", "match"),
    [
        ((-1.0, -2.0, -3.0, -4.0), "n \\+ p = 5"),
        ((-1.0, -2.0, -3.0, -4.0, 0.0), "left half plane"),
        ((-1.0, -2.0, -3.0, -4.0 + 1.0j, -4.0 + 1.0j), "conjugate"),
    ],
)
def test_invalid_poles_are_rejected(poles: tuple[complex, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        observer_gains(ObserverDesign(poles=poles))


def test_invalid_factors_are_rejected() -> None:
    with pytest.raises(ValueError, match="zeta"):
        observer_gains(ObserverDesign(zeta=-1.0))


@pytest.mark.parametrize("dt", DTS)
def test_discrete_matrices_match_scipy_expm(dt: float) -> None:
    obs = GPIObserver(observer_gains(ObserverDesign()))
    ref = scipy.linalg.expm(_augmented(obs) * dt)[: obs.N]
    Ad, Bd, Ld = obs.discrete_matrices(dt)
    got = np.hstack([Ad, Bd[:, None], Ld[:, None]])
    # Compare in balanced coordinates (state j scaled by 20^j) where all entries are O(1).
    d = np.concatenate([20.0 ** np.arange(5), [20.0**2, 1.0]])
    rel = (got - ref) * d[None, :] / d[: obs.N, None]
    assert np.max(np.abs(rel)) < 1e-11


@pytest.mark.parametrize("dt", DTS)
def test_discrete_poles_are_exp_of_design_poles(dt: float) -> None:
    design = ObserverDesign()
    obs = GPIObserver(observer_gains(design))
    Ad, _, _ = obs.discrete_matrices(dt)
    target = np.real(np.poly(np.exp(observer_poles(design) * dt)))
    np.testing.assert_allclose(np.poly(Ad), target, rtol=0, atol=1e-12)


def test_expm_matches_scipy_on_random_matrices() -> None:
    rng = np.random.default_rng(3)
    for scale in (1e-3, 1.0, 30.0):
        a = rng.normal(size=(6, 6)) * scale
        ref = scipy.linalg.expm(a)
        np.testing.assert_allclose(expm(a), ref, rtol=1e-11, atol=1e-12 * np.abs(ref).max())


def _rk4_observer(obs: GPIObserver, xi: np.ndarray, y: np.ndarray, b: np.ndarray,
                  dt: float, steps: int) -> np.ndarray:
    A, B, L = obs.A_err, obs.B, obs.L

    def f(x: np.ndarray) -> np.ndarray:
        return A @ x + np.outer(B, b) + np.outer(L, y)

    h = dt / steps
    x = xi.copy()
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("dt", DTS)
def test_step_is_the_exact_zoh_solution(dt: float) -> None:
    rng = np.random.default_rng(11)
    obs = GPIObserver(observer_gains(ObserverDesign()))
    obs.reset(rng.normal(size=2), rng.normal(size=2))
    xi0 = obs.xi
    y, b = rng.normal(size=2), rng.normal(size=2)
    obs.step(dt, y, b)
    ref = _rk4_observer(obs, xi0, y, b, dt, steps=int(round(dt / 2e-6)))
    scale = np.abs(ref).max(axis=1, keepdims=True) + 1.0
    assert np.max(np.abs(obs.xi - ref) / scale) < 1e-9


def test_observer_tracks_a_cubic_disturbance_exactly() -> None:
    # y'' = b + z with z a quadratic in t (a cubic internal model covers it): after the
    # transient the estimates match the true position, velocity and disturbance.
    obs = GPIObserver(observer_gains(ObserverDesign()))
    dt = 1e-3
    obs.reset(np.zeros(2), np.zeros(2))
    t = 0.0
    for _ in range(3000):
        # position q(t) = t^4/12 + 0.5 t^2 (b = 1): q'' = 1 + t^2, so z = t^2.
        q = np.array([t**4 / 12 + 0.5 * t**2, -(t**4 / 12 + 0.5 * t**2)])
        obs.step(dt, q, np.array([1.0, -1.0]))
        t += dt
    q = t**4 / 12 + 0.5 * t**2
    th = t - dt / 2
    q_half = th**4 / 12 + 0.5 * th**2
    e1, e2, z1 = obs.estimates()
    # The held y lags the true y within each step: tolerance is set by dt, not by round-off.
    np.testing.assert_allclose(e1, [q, -q], rtol=1e-3)
    # Measured relative errors at t = 3 s: 5.4e-4 (e1), 7.5e-4 (e2), 9.2e-3 (z1); e1 is the
    # half-tick lag of the held y (q' dt / 2 / q = 5.3e-4: against q(t - dt/2) it is 8.9e-6).
    np.testing.assert_allclose(e2, [t**3 / 3 + t, -(t**3 / 3 + t)], rtol=2e-3)  # was 1e-2
    np.testing.assert_allclose(e1, [q_half, -q_half], rtol=1e-4)
    np.testing.assert_allclose(z1, [t**2, -(t**2)], rtol=2e-2)


def test_cache_is_bounded_and_quantised() -> None:
    obs = GPIObserver(observer_gains(ObserverDesign()))
    Ad1, _, _ = obs.discrete_matrices(1e-3)
    Ad2, _, _ = obs.discrete_matrices(1e-3 + 1e-13)  # same ns bucket
    assert np.array_equal(Ad1, Ad2)
    for k in range(200):
        obs.discrete_matrices(1e-3 + k * 1e-6)
    assert len(obs._cache) <= 64


def test_invalid_inputs() -> None:
    obs = GPIObserver(observer_gains(ObserverDesign()))
    with pytest.raises(ValueError):
        obs.step(0.0, np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError):
        obs.step(float("nan"), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError):
        GPIObserver(np.array([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError):
        obs.reset(np.zeros(3))
