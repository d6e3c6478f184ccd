"""Losing the predecessor at the paper's speed (0.5 rad/s, 2 m/s), in one process.

The paper scenario (scenarios/paper.toml) with an outage of the link L -> F1 starting at 25 s
(on the circle): 1, 3 and 10 s. Asserted from the true states of the telemetry: the follower
never reverses, its speed during the stop never exceeds its speed at the last fresh tick, and
the local error |p_F(t) - p_L(t - T)| stays below 1 mm from at most 10 s after the link returns.
Plus unit tests of ``agents/outage.py``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agents.control_output import MODE_REST, MODE_STALE, MODE_TRACK
from agents.outage import CATCHUP_MIN_S, CatchUp, SafeStop, catchup_duration
from tests.helpers.outage import T_LOST, T, local_error, run_outage

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"






@pytest.mark.parametrize("outage_s", [1.0, 3.0, 10.0])
def test_outage_at_paper_speed(outage_s):
    res = run_outage(outage_s)
    F = res.telemetry["F1"]
    t, v, mode = F["t_s"], F["v_mps"], F["mode"]
    g = res.guards["F1"]
    t_back = T_LOST + outage_s
    t_err, e = local_error(res)
    # Before the fault: tracking at 2 m/s on the circle.
    before = (t > 22.0) & (t < T_LOST)
    assert np.all(mode[before] == MODE_TRACK) and np.all(np.abs(v[before] - 2.0) < 1e-2)
    # The stop: from the first tick past the extrapolation horizon to the resume.
    stopped = (mode == MODE_REST) | ((mode == MODE_STALE) & (F["stale"] == 1))
    i_fresh = int(np.nonzero((mode == MODE_TRACK) & (t < T_LOST + T + 0.01))[0][-1])
    v_fresh = v[i_fresh]
    horizon = t >= t[i_fresh] + 0.1 + 2e-3
    stop = stopped & horizon & (t < t_back + T)
    assert g["rest_entries"] == 1 and g["resumes"] == 1
    assert stop.sum() > 0.3 / 1e-3
    v_stop_max = float(v[stop].max())
    # Time to 1 mm: from the return of the link until the error stays below 1 mm.
    above = np.nonzero((t_err >= t_back) & (e >= 1e-3))[0]
    t_1mm = float(t_err[above[-1]] - t_back) if len(above) else 0.0
    print(f"\noutage {outage_s:.0f} s: v before {v_fresh:.4f}, max in the stop {v_stop_max:.4f}, "
          f"min speed {v.min():.2e} m/s, max error {e[t > T_LOST].max():.3f} m, "
          f"time to 1 mm {t_1mm:.2f} s, final error {e[-1]:.2e} m, guards {g}")
    assert v.min() >= 0.0  # no reversal (no speed floor is set: the plant could reverse)
    # From the first tick that is not tracking (the fault noticed) to the resume, the true
    # speed never exceeds its value at that tick: exactly, no tolerance (the law's quadratic
    # extrapolation of the circle would speed the car up by 0.15 %; a is clipped at 0 there).
    i_det = int(np.nonzero((t > T_LOST) & (mode != MODE_TRACK))[0][0])
    i_res = i_det + int(np.nonzero(mode[i_det:] == MODE_TRACK)[0][0])
    assert float(v[i_det:i_res].max()) <= float(v[i_det])
    assert float(v[i_det]) <= v_fresh + 1e-3 * 1e-3  # one 1 ms tick at |a| <= 1e-3 m/s^2
    assert np.all(np.diff(v[stop]) <= 1e-9)  # never speeds up while stopped
    assert 0.0 < t_1mm <= 10.0
    assert e[-1] < 1e-4


def test_long_outage_ends_at_rest_on_the_path():
    # 10 s at 2 m/s with rest_decel 0.5 m/s^2: stopped (speed < 1 mm/s) before the link returns,
    # and still on the circle of radius 4 (the current path) while stopping.
    res = run_outage(10.0)
    F = res.telemetry["F1"]
    t = F["t_s"]
    resting = (F["mode"] == MODE_REST) & (t < T_LOST + 10.0 + T)
    assert F["v_mps"][resting][-1] < 1e-3
    r = np.hypot(F["x_m"][resting], F["y_m"][resting])
    assert np.all(np.abs(r - 4.0) < 0.01)


# ------------------------------------------------------------------------- unit tests


def test_catchup_quintic_boundary_conditions_and_bound():
    d0, dd0 = np.array([3.0, -4.0]), np.array([-2.0, 0.5])
    cu = CatchUp.plan(10.0, d0, dd0, accel_max_mps2=2.0)
    dx, dy, vx, vy = cu.offset(10.0)
    np.testing.assert_allclose([dx, dy, vx, vy], [3.0, -4.0, -2.0, 0.5], atol=1e-12)
    assert cu.offset(10.0 + cu.duration_s) == (0.0, 0.0, 0.0, 0.0) and cu.done(10.0 + cu.duration_s)
    # |D''| by finite differences of D' on a fine grid: within the bound, and the bound is tight
    # (a 5 % shorter catch-up breaks it).
    ts = np.linspace(10.0, 10.0 + cu.duration_s, 20001)
    vel = np.array([cu.offset(s)[2:] for s in ts])
    acc = np.hypot(*np.gradient(vel, ts, axis=0).T)
    assert acc.max() <= 2.0 * 1.001 and acc.max() > 0.99 * 2.0
    short = CatchUp(10.0, d0, dd0, 0.95 * cu.duration_s)
    vel_s = np.array([short.offset(s)[2:] for s in np.linspace(10.0, 10.0 + short.duration_s,
                                                               20001)])
    acc_s = np.hypot(*np.gradient(vel_s, np.linspace(10.0, 10.0 + short.duration_s, 20001),
                                  axis=0).T)
    assert acc_s.max() > 2.0
    assert catchup_duration(np.zeros(2), np.zeros(2), 2.0) == CATCHUP_MIN_S
    with pytest.raises(ValueError):
        catchup_duration(d0, dd0, 0.0)


def test_catchup_speed_is_bounded_after_an_outage_of_any_length():
    # A 30 s outage on a straight road at 2 m/s: the car stood still, the reference is 60 m on.
    # The acceleration bound alone lets |D'| reach 1.875 x 60 m / 13 s = 8.5 m/s (the car's
    # speed 10.5 m/s, past the divergence threshold); the speed bound stretches the catch-up.
    d0, dd0 = np.array([-60.0, 0.0]), np.array([-2.0, 0.0])
    fast = CatchUp.plan(0.0, d0, dd0, accel_max_mps2=2.0)
    slow = CatchUp.plan(0.0, d0, dd0, accel_max_mps2=2.0, speed_max_mps=3.0)

    def peak_speed(cu):
        ts = np.linspace(0.0, cu.duration_s, 20001)
        return float(np.max([np.hypot(*cu.offset(t)[2:]) for t in ts]))

    assert peak_speed(fast) > 8.0  # the defect this bound fixes
    assert peak_speed(slow) <= 3.0 * 1.001 and slow.duration_s > fast.duration_s
    # tight: a 5 % shorter catch-up would be faster than the bound
    assert peak_speed(CatchUp(0.0, d0, dd0, 0.95 * slow.duration_s)) > 3.0
    # the speed at the resume is kept (D'(t0) = dd0 whatever the duration): the bound is raised
    # to it instead of making every duration infeasible
    quick = CatchUp.plan(0.0, np.zeros(2), np.array([0.0, -4.0]), 2.0, speed_max_mps=3.0)
    assert peak_speed(quick) <= 4.0 * 1.001
    with pytest.raises(ValueError):
        catchup_duration(d0, dd0, 2.0, speed_max_mps=0.0)


def test_safe_stop_bounds_and_dead_reckoning():
    stop = SafeStop(rest_decel_mps2=0.5, rest_lat_accel_mps2=1.0)
    with pytest.raises(ValueError):
        SafeStop(0.5, 0.0)
    for _ in range(200):  # a tight turn: 2 m/s at w = 2 rad/s, kappa = 1 1/m
        stop.observe_command(2.0, 2.0, 1e-3)
    stop.enter(2.0, 0.3, cap_mps=1.9)
    assert math.isclose(stop.curvature_per_m, 1.0 / 4.0)  # clipped: s0^2 kappa <= 1 m/s^2
    dt = 1e-3
    speeds, lat = [], []
    for k in range(10000):
        a, w = stop.command(k > 500, dt)
        assert -0.5 - 1e-12 <= a <= 0.0
        lat.append(stop.speed_mps * abs(w))
        speeds.append(stop.speed_mps)
    speeds = np.array(speeds)
    assert np.all(np.diff(speeds) <= 0.0) and speeds.min() >= 0.0
    assert abs(speeds[400] - 1.9) < 1e-12  # brought down to the cap, then coasting
    assert max(lat) <= 1.0 + 1e-12 and speeds[-1] < 1e-3
    # A speed estimate that is too high never makes the final approach reverse a car whose
    # observed speed is lower: the observed speed limits the deceleration.
    stop2 = SafeStop(0.5, 1.0)
    stop2.enter(1.0, 0.0)
    a, _ = stop2.command(True, dt, observed_speed_mps=0.01)
    assert math.isclose(a, -0.01 / 0.5)
    a, _ = stop2.command(True, dt, observed_speed_mps=-0.2)
    assert a == 0.0
