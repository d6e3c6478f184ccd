"""Unit tests of FollowerController (eq. 22-25, 28-29) and its stale/rest/resume policy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.config import CarConfig, FollowerOptions, InitialState
from agents.control_output import MODE_REST, MODE_STALE, MODE_TRACK
from agents.delayed_reference import DelayedReference
from agents.flatness import M
from agents.follower import FollowerController

DT = 1e-3


def cfg(**kw) -> CarConfig:
    return CarConfig(car_id="f1", role="follower", follows="leader", **kw)


def ref(p=(0.0, 0.0), dp=(1.0, 0.0), stale=False, stale_for=0.0, ext=0.0, valid=True, tq=0.0):
    return DelayedReference(tq, np.array(p, float), np.array(dp, float), stale, stale_for, ext,
                            11, valid)


def test_validation():
    with pytest.raises(ValueError, match="needs role 'follower', got 'leader'"):
        FollowerController(CarConfig(car_id="L", role="leader"))
    with pytest.raises(ValueError, match=r"CarConfig.s_min_mps must be > 0, got 0.0"):
        FollowerController(cfg(s_min_mps=0.0))
    f = FollowerController(cfg())
    with pytest.raises(ValueError, match="step called before start"):
        f.step(0.0, DT, np.zeros(2), ref())
    with pytest.raises(ValueError, match=r"no reference sample yet \(ref.valid False\)"):
        f.start(0.0, np.zeros(2), ref(valid=False))


def test_law_and_observer_input_are_consistent():
    # b = M(v_g) u equals the flat acceleration a of eq. (22) (the same M in law and observer).
    f = FollowerController(cfg(follower=FollowerOptions(m_from="unclutched")))
    f.start(0.0, np.array([0.3, -0.2]), ref())
    rng = np.random.default_rng(1)
    for k in range(3000):
        t = k * DT
        y = np.array([t + 0.3, -0.2]) + 1e-3 * rng.standard_normal(2)
        out = f.step(t, DT, y, ref(p=(t, 0.0)))
        e = y - np.array([t, 0.0])
        a_vec = -out.c * out.z1 - f.law.k1 * out.c * out.e2_hat - f.law.k0 * e
        v = out.e2_hat + np.array([1.0, 0.0])
        if np.hypot(*v) >= f.cfg.s_min_mps:
            assert np.allclose(M(v) @ out.u, a_vec, rtol=1e-12, atol=1e-12)
    assert out.c == 1.0 and out.mode == MODE_TRACK


def test_tick_ordering_late_ticks_and_default_v_hat():
    """Ported from the leader: xi_k = Ad(t_k - t_{k-1}) xi_{k-1} + Bd b_{k-1} + Ld e_{k-1} with
    b_{k-1} = a_vec_{k-1} of eq. (22) and e_{k-1} = y_{k-1} - r_{k-1}; u_k uses xi_k and e_k; and
    M(v_hat) u = a_vec with v_hat = c e2_hat + r' of eq. (23) (default m_from="v_hat") while the
    clutch is strictly between 0 and 1."""
    from agents.plant import Plant
    from agents.references import Circle

    circle, T = Circle(4.0, 0.5), 0.5
    f = FollowerController(cfg(delay_s=T, clutch_eps_s=0.4))  # short clutch: c sweeps (0, 1)
    assert f.cfg.follower.m_from == "v_hat"

    def delayed(t: float) -> DelayedReference:
        q = circle.evaluate(t - T)
        return DelayedReference(t - T, q.p, q.dp, False, 0.0, 0.0, 11, True)

    r0 = delayed(0.0)
    plant = Plant(InitialState(float(r0.p[0]) + 0.3, float(r0.p[1]) - 0.3,
                               math.atan2(r0.dp[1], r0.dp[0]) - 0.3, 1.5))
    rng = np.random.default_rng(7)
    t = 0.0
    f.start(t, plant.position, r0)
    prev = None
    cs, v_alt_gap = [], 0.0
    for _ in range(400):
        dt = 1e-3 + float(rng.uniform(0.0, 3e-4))  # late ticks: the elapsed time is not DT
        y = plant.position
        r = delayed(t)
        xi_before = f.law.observer.xi
        out = f.step(t, DT, y, r)
        if prev is None:
            np.testing.assert_array_equal(f.law.observer.xi, xi_before)  # nothing to advance yet
        else:
            xi_prev, e_prev, b_prev, dt_prev = prev
            Ad, Bd, Ld = f.law.observer.discrete_matrices(dt_prev)
            expected = Ad @ xi_prev + np.outer(Bd, b_prev) + np.outer(Ld, e_prev)
            np.testing.assert_allclose(f.law.observer.xi, expected, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(out.e_hat, f.law.observer.xi[0])  # u_k from xi_k
        np.testing.assert_array_equal(out.e2_hat, f.law.observer.xi[1])
        np.testing.assert_array_equal(out.z1, f.law.observer.xi[2])
        # Eq. (22) written independently, with the current measurement e_k.
        e = y - r.p
        c = out.c
        a_vec = -c * out.z1 - f.law.k1 * c * out.e2_hat - f.law.k0 * e
        v_hat = c * out.e2_hat + r.dp  # eq. (23)
        assert not out.guard_s_min
        np.testing.assert_allclose(M(v_hat) @ out.u, a_vec, rtol=1e-12, atol=1e-12)
        # The unclutched M (e2_hat + r') would be a different law while 0 < c < 1.
        v_alt_gap = max(v_alt_gap, float(np.max(np.abs(M(out.e2_hat + r.dp) @ out.u - a_vec))))
        cs.append(c)
        prev = (f.law.observer.xi, e, a_vec, dt)
        plant.advance(out.u, dt)
        t += dt
    cs = np.array(cs)
    assert cs[0] == 0.0 and np.sum((cs > 0.1) & (cs < 0.9)) > 100 and cs[-1] == 1.0
    assert v_alt_gap > 1e-3


def test_clutch_zero_at_start_gives_pure_proportional_law():
    f = FollowerController(cfg())
    y = np.array([0.5, 0.25])
    f.start(0.0, y, ref())
    out = f.step(0.0, DT, y, ref())
    # c = 0: a_vec = -k0 e, v_hat = p_L'(t - T) = (1, 0): u = M_inv((1, 0)) a_vec.
    assert out.c == 0.0
    assert np.allclose(out.u, [-4.0 * 0.5, -4.0 * 0.25])


def test_use_disturbance_false_means_observer_order_two_and_z_zero():
    f = FollowerController(cfg(follower=FollowerOptions(use_disturbance=False)))
    assert f.law.observer.N == 2 and f.law.observer.p == 0
    assert np.allclose(f.law.observer.l, [400.0, 40.0])  # (s + 20)^2
    f.start(0.0, np.array([0.1, 0.0]), ref())
    for k in range(100):
        out = f.step(k * DT, DT, np.array([0.1 + k * DT, 0.0]), ref(p=(k * DT, 0.0)))
    assert np.all(out.z1 == 0.0)


def test_singularity_guard_keeps_last_direction():
    f = FollowerController(cfg())
    f.start(0.0, np.zeros(2), ref(dp=(0.0, 1.0)))
    out = f.step(0.0, DT, np.zeros(2), ref(dp=(0.0, 0.0)))
    assert out.guard_s_min and f.guards.s_min == 1
    # The velocity used for M is s_min along +y (the last direction), so a pure +y flat
    # acceleration maps to a = |a_vec|, w = 0.
    out = f.step(DT, DT, np.array([0.0, -0.1]), ref(dp=(0.0, 0.0)))
    assert out.guard_s_min and math.isclose(out.u[1], 0.0, abs_tol=1e-9) and out.u[0] > 0.0


def test_reversal_flag_counts():
    f = FollowerController(cfg(follower=FollowerOptions(m_from="unclutched")))
    f.start(0.0, np.zeros(2), ref())
    f.law.observer.reset(np.zeros(2), np.array([-3.0, 0.0]))  # e2_hat + r' = (-2, 0): backwards
    out = f.step(0.0, DT, np.zeros(2), ref())
    assert out.guard_reversal and f.guards.reversal == 1


def test_stale_rest_resume_policy():
    """Closed loop on a real plant along a line at 1 m/s: the law on the extrapolated
    reference, the coast once it is held (a = 0), rest after the timeout (a in [-0.5, 0],
    w = 0 on a straight path), at rest without reversing, then the resume."""
    from agents.plant import Plant

    c = cfg()
    f = FollowerController(c)
    timeout = c.reconstruction.stale_timeout_s
    plant = Plant(InitialState(0.0, 0.0, 0.0, 1.0))
    f.start(0.0, plant.position, ref())
    t = 0.0

    def tick(r: DelayedReference):
        nonlocal t
        out = f.step(t, DT, plant.position, r)
        plant.advance(out.u, DT, 1)
        t += DT
        return out

    for _ in range(3000):  # track the line p = (t, 0)
        out = tick(ref(p=(t, 0.0)))
    assert out.mode == MODE_TRACK and abs(plant.state[3] - 1.0) < 1e-3
    v_fresh = plant.state[3]
    t_lost = t
    t_new = t_lost - DT  # newest sample, on the reference's clock (p = (t, 0), t_query = t)
    speeds, accels, turns, modes, law = [], [], [], [], []
    while t - t_lost < timeout + 4.0:
        ext = min(t - t_new, 0.1)
        out = tick(ref(p=(t_new + ext, 0.0), dp=(1.0, 0.0), stale=True, stale_for=t - t_new,
                       ext=ext, tq=t))
        speeds.append(plant.state[3])
        accels.append(out.u[0])
        turns.append(out.u[1])
        modes.append(out.mode)
        law.append(t - DT - t_new <= 0.1)  # extrapolating: the law still runs
    modes, speeds, accels, law = map(np.array, (modes, speeds, accels, law))
    assert np.all(modes[law] == MODE_STALE)
    coast = (modes == MODE_STALE) & ~law
    n_law, n_coast = int(law.sum()), int(coast.sum())
    assert n_law > 0 and n_coast > 0
    assert np.all(modes[: n_law + n_coast] == MODE_STALE)  # extrapolate, coast, then rest
    assert np.all(modes[n_law + n_coast:] == MODE_REST) and f.guards.rest_entries == 1
    assert abs((n_law + n_coast) * DT - timeout) < 2.5 * DT
    assert np.all(np.abs(accels[coast]) <= 0.5 + 1e-12) and np.all(accels[coast] <= 0.0)
    speeds = speeds[n_law:]
    turns = turns[n_law:]
    accels_stop = accels[n_law:]
    assert np.all(accels_stop >= -0.5 - 1e-12) and np.all(accels_stop <= 0.0)
    assert np.all(np.abs(np.array(turns)) < 1e-6)  # straight path: kappa ~ 0
    assert np.all(np.diff(speeds) <= 1e-12) and speeds.max() <= v_fresh + 1e-9
    assert speeds.min() >= 0.0 and speeds[-1] < 5e-3  # (nearly) at rest, never reversed
    assert f.guards.resumes == 0
    # Fresh again, the reference 3 m ahead: resume once, the clutch restarts at 0, the shifted
    # reference starts on the car (zero error) and the error to the true reference closes.
    out = tick(ref(p=(t, 0.0)))
    assert out.mode == MODE_TRACK and out.c == 0.0 and f.guards.resumes == 1
    np.testing.assert_allclose(out.ref_p, plant.state[:2] - DT * plant.state[3] * np.array(
        [1.0, 0.0]), atol=1e-9)
    while True:
        out = tick(ref(p=(t, 0.0)))
        assert out.mode == MODE_TRACK and f.guards.resumes == 1
        assert plant.state[3] >= 0.0
        if t > t_lost + timeout + 4.0 + 15.0:
            break
    assert np.hypot(plant.state[0] - (t - DT), plant.state[1]) < 1e-3


def test_no_sample_at_all_means_rest():
    f = FollowerController(cfg())
    f.start(0.0, np.zeros(2), ref())
    out = f.step(0.0, DT, np.zeros(2), ref(valid=False, stale=True, stale_for=math.inf))
    assert out.mode == MODE_REST and f.guards.rest_entries == 1


def test_car_wraps_follower(tmp_path):
    from agents.car import TELEMETRY_COLUMNS, Car
    from agents.delayed_reference import PositionSample

    c = cfg(initial=InitialState(0.0, 0.0, 0.0, 1.0))
    car = Car(c, None, np.random.default_rng(0))
    for j in range(-100, 1):
        tt = j / 100.0
        car.receive(PositionSample(j + 100, tt, tt, tt + 0.5, 0.0))  # leader 0.5 m ahead
    p = car.measured_position(-0.3)
    assert np.allclose(p, [-0.3, 0.0])
    car.start(0.0)
    rec = car.tick(0.0, DT, 1)
    row = rec.row()
    # the runtime's columns, then the GPI law's (its observer input b)
    assert car.columns == (*TELEMETRY_COLUMNS, "bx_mps2", "by_mps2") and len(row) == 28
    assert np.allclose(car.measured_position(0.0), rec.y_meas)
    assert car.time_s == pytest.approx(DT)
    assert car.guards()["saturation"] == 0 and car.history_outcomes()["accepted"] == 101
    with pytest.raises(ValueError):
        car.tick(0.0, DT, 1)  # time went backwards
