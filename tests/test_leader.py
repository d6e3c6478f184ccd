"""The leader controller, eq. (13)-(15), in a simple closed loop (Plant + LeaderController)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.config import CarConfig, InitialState, LeaderOptions
from agents.flatness import M
from agents.leader import LeaderController
from agents.plant import Plant
from agents.references import Circle, PaperBlend, Reference

PAPER_LEADER = InitialState(2.3, -0.3, math.pi / 2 - 0.3, 0.4)
# Linear sampled-data steady error of the position-observer leader on the 4 m, 0.5 rad/s circle
# at 1 kHz (computed independently in tests/test_linear_independent.py).
LEADER_POSITION_PRED_M = 8.32e-4


def _run(ref: Reference, init: InitialState, duration_s: float,
         opts: LeaderOptions | None = None, rate_hz: float = 1000.0):
    opts = opts if opts is not None else LeaderOptions()
    ctl = LeaderController(CarConfig(car_id="L", role="leader", leader=opts), ref)
    plant = Plant(init)
    dt = 1.0 / rate_hz
    n = int(round(duration_s * rate_hz))
    ctl.start(0.0, plant.position)
    t = np.arange(n) * dt
    err = np.empty(n)
    for k in range(n):
        err[k] = np.linalg.norm(plant.position - ref.evaluate(t[k]).p)
        out = ctl.step(t[k], dt, plant.position)
        plant.advance(out.u, dt, 1)
    return t, err, ctl


def _on_circle(circle: Circle) -> InitialState:
    r = circle.evaluate(0.0)
    return InitialState(float(r.p[0]), float(r.p[1]), math.atan2(r.dp[1], r.dp[0]),
                        float(np.hypot(*r.dp)))


@pytest.fixture(scope="module")
def paper_run():
    return _run(PaperBlend(), PAPER_LEADER, 40.0)


def test_leader_converges_on_the_paper_reference(paper_run) -> None:
    t, err, ctl = paper_run
    assert err[0] > 0.1  # it starts well off the reference
    rms_last10 = float(np.sqrt(np.mean(err[t >= 30.0] ** 2)))
    # Measured 4.4e-13 m: on the circle the held feedforward is exact (u is constant), so only
    # round-off remains; 1e-9 m leaves a margin of three decades for platform differences.
    assert rms_last10 < 1e-9
    # The blend seen by the leader: the error stays small while the ellipse turns into the circle.
    blend = (t >= 15.0) & (t <= 20.0)
    assert float(np.max(err[blend])) < 1e-3
    assert ctl.guards.s_min == 0 and ctl.guards.reversal == 0


def test_circle_steady_error_both_observer_variants() -> None:
    circle = Circle(4.0, 0.5)
    start = _on_circle(circle)
    t, err_e, _ = _run(circle, start, 15.0, LeaderOptions(observer_on="tracking_error"))
    _, err_p, _ = _run(circle, start, 15.0, LeaderOptions(observer_on="position"))
    steady = t >= 10.0
    e_err, e_pos = float(np.max(err_e[steady])), float(np.max(err_p[steady]))
    # Measured: 1.1e-13 m (tracking error: round-off) and 7.90e-4 m (position: the held
    # feedforward seen by the observer). Bounds: a margin of 1e4 on round-off; for the paper's
    # observer the linear sampled-data prediction 8.32e-4 m (test_linear_independent.py; 5 % off
    # because the car's acceleration rotates within a tick) x [0.8, 1.2] (was 1e-4..5e-3).
    assert e_err < 1e-9
    assert 1e-4 < e_pos < 5e-3
    assert 0.8 * LEADER_POSITION_PRED_M < e_pos < 1.2 * LEADER_POSITION_PRED_M
    # Steady: the position variant's error is constant in the last 5 s (not still converging).
    assert float(np.ptp(err_p[steady])) < 1e-3 * e_pos


def test_literal_clutch_needs_the_speed_guard(paper_run) -> None:
    t, err, ctl = _run(PaperBlend(), PAPER_LEADER, 25.0, LeaderOptions(clutch="literal"))
    # At t = 0 the literal v_sm = c e2_hat = 0: M is singular and the s_min guard must act.
    assert ctl.guards.s_min > 0
    # It still converges (measured 2.8e-8 m at 25 s, 4e-13 m RMS over [30, 40] s)...
    assert float(err[-1]) < 1e-6
    assert float(err[-1]) < 1e-2 * float(np.max(err[(t >= 20.0) & (t < 21.0)]))
    # ...but is worse at start-up than the default (measured max over [eps, 10] s: 0.25 vs 0.17).
    t_d, err_d, _ = paper_run
    window, window_d = (t >= 2.5) & (t <= 10.0), (t_d >= 2.5) & (t_d <= 10.0)
    assert float(np.max(err[window])) > float(np.max(err_d[window_d]))


@pytest.mark.parametrize("m_from", ["v_sm", "e2_hat"])
def test_tick_ordering_and_late_ticks(m_from: str) -> None:
    """xi_{k+1} = Ad(t_{k+1} - t_k) xi_k + Bd b_k + Ld y_k; u_k uses xi_k and y_k;
    M(v_M) u = a_vec of eq. (13) with v_M = v_sm (default) or v_hat (``m_from="e2_hat"``)."""
    ref = PaperBlend()
    ctl = LeaderController(CarConfig(car_id="L", role="leader",
                                     leader=LeaderOptions(m_from=m_from)), ref)
    plant = Plant(PAPER_LEADER)
    rng = np.random.default_rng(7)
    t = 0.0
    ctl.start(t, plant.position)
    prev = None
    n_distinct = 0
    for _ in range(300):
        dt = 1e-3 + float(rng.uniform(0.0, 3e-4))  # late ticks
        y = plant.position
        xi_before = ctl.law.observer.xi
        out = ctl.step(t, 1e-3, y)
        if prev is not None:
            xi_prev, y_prev, b_prev, dt_prev = prev
            Ad, Bd, Ld = ctl.law.observer.discrete_matrices(dt_prev)
            expected = Ad @ xi_prev + np.outer(Bd, b_prev) + np.outer(Ld, y_prev)
            np.testing.assert_allclose(ctl.law.observer.xi, expected, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(out.e_hat, expected[0], rtol=1e-12, atol=1e-14)
        else:
            np.testing.assert_array_equal(ctl.law.observer.xi, xi_before)
        r = ref.evaluate(t)
        v_sm = out.c * out.e2_hat + r.dp  # velocity_error clutch, tracking-error observer
        v_hat = out.e2_hat + r.dp
        # Eq. (13) written out: a_vec = p*'' - k1 (v_sm - p*') - k0 (y - p*).
        a_vec = r.ddp - ctl.law.k1 * (v_sm - r.dp) - ctl.law.k0 * (y - r.p)
        v_m = v_sm if m_from == "v_sm" else v_hat
        np.testing.assert_allclose(M(v_m) @ out.u, a_vec, rtol=1e-12, atol=1e-12)
        if out.c < 0.5 and np.hypot(*out.e2_hat) > 1e-2:  # the other M: a different law
            v_other = v_hat if m_from == "v_sm" else v_sm
            assert np.max(np.abs(M(v_other) @ out.u - a_vec)) > 1e-6
            n_distinct += 1
        prev = (ctl.law.observer.xi, y - r.p, a_vec - r.ddp, dt)
        plant.advance(out.u, dt)
        t += dt
    assert n_distinct > 200


def test_m_from_e2_hat_paper_reading_converges_and_starts_better(paper_run) -> None:
    # Paper eq. (13)/(14) read literally: M from the unsmoothed estimate (x_hat_2L), only the k1
    # term smoothed. Same law once c = 1, so both converge alike; during the clutch it is the
    # better one on the paper scenario.
    t, err, ctl = _run(PaperBlend(), PAPER_LEADER, 25.0, LeaderOptions(m_from="e2_hat"))
    t_d, err_d, _ = paper_run
    after, after_d = t >= 2.5, (t_d >= 2.5) & (t_d <= 25.0)
    mx, mx_d = float(np.max(err[after])), float(np.max(err_d[after_d]))
    rms = float(np.sqrt(np.mean(err[after] ** 2)))
    rms_d = float(np.sqrt(np.mean(err_d[after_d] ** 2)))
    print(f"\nleader after clutch [2.5, 25] s: m_from='v_sm' max {mx_d:.4f} rms {rms_d:.4e} m; "
          f"m_from='e2_hat' max {mx:.4f} rms {rms:.4e} m; at 25 s {err[-1]:.2e} vs "
          f"{err_d[len(err) - 1]:.2e} m")
    assert ctl.guards.s_min == 0 and ctl.guards.reversal == 0
    # Converges like the default (measured 2.84e-8 m at 25 s for both; the default reaches
    # 4e-13 m RMS over [30, 40] s, test_leader_converges_on_the_paper_reference).
    assert float(err[-1]) < 1e-6
    assert abs(float(err[-1]) / float(err_d[len(err) - 1]) - 1.0) < 1e-3
    # Measured max after the clutch 0.1519 ("e2_hat") vs 0.1714 m ("v_sm"), RMS 1.75e-2 vs
    # 2.10e-2 m over [2.5, 25] s.
    assert mx < 0.95 * mx_d and rms < 0.95 * rms_d
    assert mx_d < float(err_d[0]) and mx < float(err[0])  # both reduce the start offset


def test_invalid_m_from() -> None:
    with pytest.raises(ValueError, match="m_from"):
        LeaderController(CarConfig(car_id="L", role="leader",
                                   leader=LeaderOptions(m_from="v_hat")),  # type: ignore[arg-type]
                         PaperBlend())


def test_current_measurement_enters_the_law_directly() -> None:
    ref = PaperBlend()
    a = LeaderController(CarConfig(car_id="A", role="leader"), ref)
    b = LeaderController(CarConfig(car_id="B", role="leader"), ref)
    y = np.array([2.3, -0.3])
    a.start(0.0, y)
    b.start(0.0, y)
    a.step(0.0, 1e-3, y)
    b.step(0.0, 1e-3, y)
    delta = np.array([1e-3, -2e-3])
    oa = a.step(1e-3, 1e-3, y)
    ob = b.step(1e-3, 1e-3, y + delta)
    np.testing.assert_array_equal(oa.e2_hat, ob.e2_hat)  # y_k has not entered the observer
    r = ref.evaluate(1e-3)
    v_sm = oa.c * oa.e2_hat + r.dp
    np.testing.assert_allclose(M(v_sm) @ (ob.u - oa.u), -a.law.k0 * delta, atol=1e-12)


def test_invalid_use() -> None:
    with pytest.raises(ValueError, match="leader"):
        LeaderController(CarConfig(car_id="F", role="follower"), PaperBlend())
    ctl = LeaderController(CarConfig(car_id="L", role="leader"), PaperBlend())
    with pytest.raises(ValueError, match="before start"):
        ctl.step(0.0, 1e-3, np.zeros(2))
    ctl.start(0.0, np.zeros(2))
    ctl.step(0.0, 1e-3, np.zeros(2))
    with pytest.raises(ValueError, match="time went"):
        ctl.step(0.0, 1e-3, np.zeros(2))
