"""An independent construction of the sampled-data follower loop checks the prediction and the
harness.

``agents.linear_model`` takes its observer matrices from the same ``GPIObserver`` the simulated
follower runs, so a structural observer error would show up in both. Here the loop is written
by hand from equations.md and discretised with scipy only (no ``agents.observer``, no
``agents.linear_model`` in the construction), one axis:

    plant     x'' = a                                    s^2, ZOH of a over each tick
    observer  e1' = e2 + l4 (e - e1)                     GPI (25), poles (s + 20)^5
              e2' = b + z1 + l3 (e - e1)
              z1' = z2 + l2 (e - e1), z2' = z3 + l1 (e - e1), z3' = l0 (e - e1)
              ZOH of (b, e) held over the tick, b_k = a_k
    law       a_k = -z1 - k1 e2_hat - k0 e_k,  e_k = x_k - r_k           (22), c = 1

and evaluated at z = exp(j w h): the steady local error on a circle of radius r is |H_d - 1| r.
The z = 0 loop (observer (s + 20)^2, states e1, e2, a = -k1 e2_hat - k0 e) and the continuous
loop are built the same way. The leader with the paper's observer on the raw position
(a = p*'' - k1 (e2_hat - p*') - k0 (y - p*), b = a) gets the same treatment.

Measured (this file's printout): the construction agrees with ``predicted_circle_error`` to
about 3e-10 relative (tolerance 1e-8), and the harness's steady circle error with it to 7.0e-6
(1 kHz) and 7.4e-6 (200 Hz) relative (tolerance 1e-4).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal as sig

from agents.config import (
    CarConfig,
    FollowerOptions,
    InitialState,
    LeaderOptions,
    ReferenceConfig,
    SimConfig,
    TimingConfig,
)
from agents.harness import SimResult, simulate
from agents.linear_model import loop_gains, predicted_circle_error
from agents.references import make_reference
from tests.helpers.linear import observer_matrices

R, W, T = 4.0, 0.5, 0.5
K0 = K1 = 4.0  # wn_c = 2, zeta_c = 1: s^2 + 4 s + 4
# (s + 20)^5 = s^5 + 100 s^4 + 4000 s^3 + 8e4 s^2 + 8e5 s + 3.2e6: (l4, l3, l2, l1, l0).
L5 = (100.0, 4000.0, 8e4, 8e5, 3.2e6)
L2 = (40.0, 400.0)  # (s + 20)^2: (l1, l0) of the z = 0 observer




def _zoh(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    n, m = B.shape
    Ad, Bd, *_ = sig.cont2discrete((A, B, np.eye(n), np.zeros((n, m))), h, method="zoh")
    return Ad, Bd


PLANT_A = np.array([[0.0, 1.0], [0.0, 0.0]])
PLANT_B = np.array([[0.0], [1.0]])


def _loop(ls: tuple[float, ...], law_xi: dict[int, float], ref_gain: complex, y_of_error: bool,
          w: float, h: float | None, b_row: int = 1) -> complex:
    """X(z)/R(z) (or X(s)/R(s) with h None) of the closed loop, state (x, x', xi).

    law_xi: coefficients of a on the observer states (index in xi); a also has -k0 x and
    ref_gain r. y_of_error: the observer's measurement is x - r (else x).
    """
    Ao, Bb, By = observer_matrices(ls, b_row)
    n = 2 + len(ls)
    K = np.zeros(n)
    K[0] = -K0
    for i, g in law_xi.items():
        K[2 + i] = g
    A = np.zeros((n, n), complex)
    B = np.zeros(n, complex)
    if h is None:
        A[:2, :2] = PLANT_A
        A[1] += K
        B[1] += ref_gain
        A[2:, 2:] = Ao
        A[2:] += np.outer(Bb, K)
        B[2:] += Bb * ref_gain
        A[2:, 0] += By
        if y_of_error:
            B[2:] -= By
        s = 1j * w
    else:
        Adp, Bdp = _zoh(PLANT_A, PLANT_B, h)
        Ado, Bdo = _zoh(Ao, np.column_stack([Bb, By]), h)
        A[:2, :2] = Adp
        A[:2] += np.outer(Bdp[:, 0], K)
        B[:2] += Bdp[:, 0] * ref_gain
        A[2:, 2:] = Ado
        A[2:] += np.outer(Bdo[:, 0], K)
        B[2:] += Bdo[:, 0] * ref_gain
        A[2:, 0] += Bdo[:, 1]
        if y_of_error:
            B[2:] -= Bdo[:, 1]
        s = np.exp(1j * w * h)
    return complex(np.linalg.solve(s * np.eye(n) - A, B)[0])


def follower_error(h: float | None, use_z: bool = True, r: float = R, w: float = W) -> float:
    """|H_d(e^{j w h}) - 1| r of the follower loop (22), (25), m."""
    if use_z:
        H = _loop(L5, {1: -K1, 2: -1.0}, K0, True, w, h)  # a = -z1 - k1 e2 - k0 (x - r)
    else:
        H = _loop(L2, {1: -K1}, K0, True, w, h)  # a = -k1 e2 - k0 (x - r)
    return abs(H - 1.0) * r


def leader_position_error(h: float, r: float = R, w: float = W) -> float:
    """Leader, observer on the raw position, eq. (13) at c = 1 (no z1 term), m.

    a = p*'' - k1 (e2_hat - p*') - k0 (x - p*): on the phasor p* = r e^{j w t} the
    feedforward is (-w^2 + j w k1 + k0) p*; the observer sees y = x and b = a.
    """
    g = -w * w + 1j * w * K1 + K0
    return abs(_loop(L5, {1: -K1}, g, False, w, h) - 1.0) * r


def _gains(use_z: bool = True):
    cfg = CarConfig(car_id="f1", role="follower", follows="leader", delay_s=T,
                    follower=FollowerOptions(use_disturbance=use_z))
    return loop_gains(cfg)


# ---------------------------------------------------------------- the prediction itself
# Not 2 kHz: there the error is near its minimum (|H_d - 1| = 2.9e-6) and the two
# discretisations' round-off in H_d (~1e-14) is already 8e-9 of it.
@pytest.mark.parametrize("rate_hz", [None, 1000.0, 200.0, 100.0])
def test_linear_model_equals_the_independent_construction(rate_hz):
    h = None if rate_hz is None else 1.0 / rate_hz
    ind = follower_error(h)
    mod = predicted_circle_error(R, W, T, _gains(), h)
    print(f"\n{rate_hz} Hz: independent {ind:.12e} m, linear_model {mod:.12e} m, "
          f"rel {mod / ind - 1:+.1e}")
    assert abs(mod / ind - 1.0) < 1e-8  # measured <= 3.2e-10


@pytest.mark.parametrize("rate_hz", [None, 1000.0, 200.0])
def test_linear_model_z0_equals_the_independent_construction(rate_hz):
    h = None if rate_hz is None else 1.0 / rate_hz
    ind = follower_error(h, use_z=False)
    mod = predicted_circle_error(R, W, T, _gains(False), h)
    print(f"\nz = 0, {rate_hz} Hz: independent {ind:.10e} m, rel {mod / ind - 1:+.1e}")
    assert abs(mod / ind - 1.0) < 1e-8


def test_independent_values_and_the_structure_they_pin():
    # Values of the control-core review (its sampled-data tables), for the record: they are what
    # the construction gives, and the construction is independent of agents/.
    assert abs(follower_error(None) / 4.037858177627e-5 - 1.0) < 1e-8
    assert abs(follower_error(1e-3) / 1.922044328173e-5 - 1.0) < 1e-8
    Ao, _, _ = observer_matrices(L5)
    assert np.allclose(np.poly(Ao), np.poly(np.full(5, -20.0)), rtol=1e-9)  # (s + 20)^5
    # The 1e-8 tolerance above separates the right loop from structural errors by many
    # decades: b entering the z1 row instead of e2, or a prediction at a neighbouring rate.
    mod = predicted_circle_error(R, W, T, _gains(), 1e-3)
    wrong_b = abs(_loop(L5, {1: -K1, 2: -1.0}, K0, True, W, 1e-3, b_row=2) - 1.0) * R
    print(f"\nb in the z1 row: {wrong_b:.4e} m vs {mod:.4e} m")
    assert abs(wrong_b / mod - 1.0) > 1e-3
    assert abs(follower_error(1.1e-3) / mod - 1.0) > 1e-3


# ---------------------------------------------------------------- the harness
def circle_config(rate_hz: float) -> SimConfig:
    leader = CarConfig(car_id="leader", role="leader",
                       initial=InitialState(R, 0.0, math.pi / 2, R * W))
    follower = CarConfig(car_id="f1", role="follower", follows="leader", delay_s=T)
    return SimConfig(cars=(leader, follower), reference=ReferenceConfig(kind="circle"),
                     timing=TimingConfig(duration_s=16.0, control_rate_hz=rate_hz,
                                         publish_rate_hz=100.0))


def steady_local_error(res: SimResult, lo: float = 12.5) -> np.ndarray:
    F, L = res.telemetry["f1"], res.telemetry["leader"]
    t = F["t_s"]
    m = t >= lo
    px = np.interp(t[m] - T, L["t_s"], L["x_m"])
    py = np.interp(t[m] - T, L["t_s"], L["y_m"])
    return np.hypot(F["x_m"][m] - px, F["y_m"][m] - py)


@pytest.mark.parametrize("rate_hz", [1000.0, 200.0])
def test_harness_steady_circle_error_equals_the_independent_construction(rate_hz):
    e = steady_local_error(simulate(circle_config(rate_hz)))
    ind = follower_error(1.0 / rate_hz)
    rel = e.mean() / ind - 1.0
    print(f"\n{rate_hz} Hz: harness {e.mean():.7e} m, independent {ind:.7e} m, rel {rel:+.2e}")
    # Measured +7.0e-6 (1 kHz), -7.4e-6 (200 Hz): the 100 Hz reconstruction of p_L(t - T) and
    # the leader's round-off; 1e-4 is a margin of 13x.
    assert abs(rel) < 1e-4


def test_leader_position_observer_steady_error_near_the_independent_prediction():
    pred = leader_position_error(1e-3)
    assert abs(pred / 8.32e-4 - 1.0) < 2e-3  # the value test_leader/test_harness_paper cite
    assert leader_position_error(2e-3) > 2.0 * pred  # grows with the period (2.79e-3 at 500 Hz)
    leader = CarConfig(car_id="leader", role="leader",
                       initial=InitialState(R, 0.0, math.pi / 2, R * W),
                       leader=LeaderOptions(observer_on="position"))
    cfg = SimConfig(cars=(leader,), reference=ReferenceConfig(kind="circle"),
                    timing=TimingConfig(duration_s=12.0))
    res = simulate(cfg)
    L = res.telemetry["leader"]
    ref = make_reference(cfg.reference)
    m = L["t_s"] >= 9.0
    ps = np.array([ref.evaluate(t).p for t in L["t_s"][m]])
    e = np.hypot(L["x_m"][m] - ps[:, 0], L["y_m"][m] - ps[:, 1])
    ratio = e.max() / pred
    print(f"\nleader, position observer: measured {e.max():.4e} m, linear {pred:.4e} m, "
          f"ratio {ratio:.4f}")
    # Measured 0.950: the linear model holds the flat acceleration, the car's rotates within a
    # tick, and this law has no z1 term to absorb that (5 % off). Band: 4x that residual.
    assert 0.8 < ratio < 1.2
