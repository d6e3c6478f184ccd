"""Flatness maps (eq. 11, 12, 18, 19) and the plant (RK4, limits, sensor, pre-roll)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.config import ActuatorLimits, InitialState
from agents.flatness import M, M_inv, flat_to_state, guard_speed, state_to_flat
from agents.plant import (
    Plant,
    PositionSensor,
    offset_rule_initial,
    preroll_state,
    rk4_step,
    unicycle_rhs,
)

finite = st.floats(-10.0, 10.0, allow_nan=False)
speed = st.floats(0.05, 5.0)
angle = st.floats(-math.pi + 1e-9, math.pi - 1e-9)


@settings(max_examples=200, deadline=None)
@given(angle, speed)
def test_M_times_M_inv_is_identity(theta: float, s: float) -> None:
    v = s * np.array([math.cos(theta), math.sin(theta)])
    np.testing.assert_allclose(M(v) @ M_inv(v), np.eye(2), atol=1e-12)
    np.testing.assert_allclose(M_inv(v) @ M(v), np.eye(2), atol=1e-12)
    assert np.linalg.det(M(v)) == pytest.approx(s, rel=1e-12)


@settings(max_examples=200, deadline=None)
@given(finite, finite, angle, speed, finite, finite)
def test_flatness_round_trip(x: float, y: float, th: float, v: float, a: float, w: float) -> None:
    state, u = np.array([x, y, th, v]), np.array([a, w])
    p, dp, ddp = state_to_flat(state, u)
    th2, v2, w2, a2 = flat_to_state(p, dp, ddp)
    assert th2 == pytest.approx(th, abs=1e-12)
    assert v2 == pytest.approx(v, rel=1e-12)
    assert w2 == pytest.approx(w, abs=1e-9 * (1 + abs(w)))
    assert a2 == pytest.approx(a, abs=1e-9 * (1 + abs(a) + abs(v * w)))
    np.testing.assert_allclose(ddp, M(dp) @ u, atol=1e-12 * (1 + abs(a) + abs(v * w)))
    np.testing.assert_allclose(M_inv(dp) @ ddp, u, atol=1e-9 * (1 + abs(a) + abs(w)))
    np.testing.assert_allclose(dp, unicycle_rhs(state, u)[:2])


def test_M_inv_second_row_is_the_corrected_eq_18() -> None:
    v = np.array([3.0, 4.0])
    np.testing.assert_allclose(M_inv(v)[1], np.array([-4.0, 3.0]) / 25.0)
    with pytest.raises(ValueError):
        M(np.zeros(2))
    with pytest.raises(ValueError):
        M_inv(np.zeros(2))


def test_guard_speed() -> None:
    v, acted = guard_speed(np.array([0.03, 0.04]), 0.1)
    assert acted
    np.testing.assert_allclose(v, [0.06, 0.08])
    v, acted = guard_speed(np.zeros(2), 0.1)
    assert acted and np.array_equal(v, [0.1, 0.0])
    v, acted = guard_speed(np.array([1.0, 0.0]), 0.1)
    assert not acted and np.array_equal(v, [1.0, 0.0])
    with pytest.raises(ValueError):
        guard_speed(np.ones(2), 0.0)


def test_rk4_follows_an_exact_arc() -> None:
    # Constant v, w: a circle of radius v / w; constant a, w = 0: a straight line.
    state = np.array([1.0, 2.0, 0.3, 2.0])
    out = rk4_step(state, np.array([0.0, 0.5]), 1.0, substeps=1000)
    th = 0.3 + 0.5
    exact = [1.0 + 4.0 * (math.sin(th) - math.sin(0.3)), 2.0 - 4.0 * (math.cos(th) - math.cos(0.3))]
    np.testing.assert_allclose(out[:2], exact, atol=1e-12)
    assert out[2] == pytest.approx(th) and out[3] == 2.0
    out = rk4_step(state, np.array([0.4, 0.0]), 2.0, substeps=3)
    dist = 2.0 * 2.0 + 0.5 * 0.4 * 4.0
    np.testing.assert_allclose(out[:2], [1.0 + dist * math.cos(0.3), 2.0 + dist * math.sin(0.3)],
                               atol=1e-12)


def test_halving_the_substep_changes_little() -> None:
    state = np.array([0.0, 0.0, 0.1, 1.0])
    u = np.array([0.3, 0.8])
    one = rk4_step(state, u, 1e-3, 1)
    two = rk4_step(state, u, 1e-3, 2)
    assert np.max(np.abs(one - two)) < 1e-15 * 10


def test_speed_floor_holds_inside_the_step() -> None:
    plant = Plant(InitialState(0.0, 0.0, 0.0, 0.05), ActuatorLimits(v_min_mps=0.0))
    acted = plant.advance(np.array([-10.0, 0.0]), 0.01, substeps=4)
    assert acted and plant.saturations == 1
    assert 0.0 <= plant.state[3] < 1e-15  # at the floor, up to round-off, never below
    # Without the floor the car would have reversed during the step; with it, it only moved
    # forward: x = v0 dt / 2 (v falls linearly to 0).
    assert plant.position[0] == pytest.approx(0.05 * 0.01 / 2, rel=1e-12)
    assert plant.last_applied[0] == pytest.approx(-5.0)


def test_limits_clip_and_count() -> None:
    lim = ActuatorLimits(v_max_mps=1.0, w_max_radps=0.5, a_max_mps2=2.0)
    plant = Plant(InitialState(0.0, 0.0, 0.0, 0.99), lim)
    u_app, acted = plant.limit(np.array([3.0, -2.0]), 0.001)
    assert acted
    np.testing.assert_allclose(u_app, [2.0, -0.5])
    plant.advance(np.array([3.0, 0.0]), 0.01)
    assert plant.state[3] == pytest.approx(1.0) and plant.saturations == 1
    assert not plant.advance(np.array([0.0, 0.1]), 0.01)
    assert plant.saturations == 1
    with pytest.raises(ValueError):
        Plant(InitialState(0.0, 0.0, 0.0, 2.0), lim)
    with pytest.raises(ValueError):
        Plant(InitialState(0.0, 0.0, 0.0, 0.5), ActuatorLimits(v_min_mps=1.0, v_max_mps=0.5))


def test_preroll_is_straight_and_ends_at_the_initial_state() -> None:
    init = InitialState(1.0, -1.0, 0.7, 0.5)
    np.testing.assert_allclose(preroll_state(init, 0.0), [1.0, -1.0, 0.7, 0.5])
    back = preroll_state(init, -2.0)
    np.testing.assert_allclose(back[:2], [1.0 - math.cos(0.7), -1.0 - math.sin(0.7)])
    # Integrating forward from the pre-roll start reaches the initial state.
    fwd = rk4_step(back, np.zeros(2), 2.0, substeps=10)
    np.testing.assert_allclose(fwd, [1.0, -1.0, 0.7, 0.5], atol=1e-12)
    with pytest.raises(ValueError):
        preroll_state(init, 0.1)


def test_offset_rule_gives_the_papers_follower() -> None:
    leader = InitialState(2.3, -0.3, math.pi / 2 - 0.3, 0.4)
    f1 = offset_rule_initial(leader, 0.5, 1)
    got = (f1.x_m, f1.y_m, f1.theta_rad, f1.v_mps)
    np.testing.assert_allclose(np.round(got, 3), [2.541, -0.791, 0.971, 0.32], atol=0)
    f2 = offset_rule_initial(f1, 0.5, 2)  # even k: the other side
    back = preroll_state(f1, -0.5)
    assert (f2.x_m, f2.y_m) == pytest.approx((back[0] - 0.3, back[1] + 0.3))
    assert f2.theta_rad == pytest.approx(f1.theta_rad + 0.3)
    with pytest.raises(ValueError):
        offset_rule_initial(leader, 0.5, 0)


def test_sensor_noise_is_seeded() -> None:
    p = np.array([1.0, 2.0])
    assert np.array_equal(PositionSensor(0.0).measure(p), p)
    a = PositionSensor(0.01, np.random.default_rng(5))
    b = PositionSensor(0.01, np.random.default_rng(5))
    samples = np.array([a.measure(p) for _ in range(2000)])
    assert np.array_equal(samples[-1], [b.measure(p) for _ in range(2000)][-1])
    assert np.std(samples[:, 0] - 1.0) == pytest.approx(0.01, rel=0.1)
    with pytest.raises(ValueError):
        PositionSensor(0.01, None)
