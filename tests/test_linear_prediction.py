"""The harness reproduces the linearised sampled-data prediction of the steady circle error.

Leader exactly on a circle (radius 4 m, 0.5 rad/s, starting on it; its observer on the tracking
error keeps it there to round-off), follower 0.5 s behind by the offset rule, 100 Hz samples.
After the transients the follower's local error |p_F(t) - p_L(t - T)| (true positions) is
constant in magnitude and equals |H_d(e^{j w dt}) - 1| r (``agents.linear_model``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.config import (
    CarConfig,
    FollowerOptions,
    InitialState,
    ReferenceConfig,
    SimConfig,
    TimingConfig,
)
from agents.harness import SimResult, simulate
from agents.linear_model import (
    H_continuous,
    closed_loop_poles,
    loop_gains,
    predicted_circle_error,
)

R, W, T = 4.0, 0.5, 0.5
DURATION = 16.0
WINDOW = (12.5, 16.0)  # "the last seconds": the loop's slowest poles are -2 (double)


def circle_config(rate_hz: float, use_disturbance: bool = True, substeps: int = 1,
                  delay_s: float = T) -> SimConfig:
    leader = CarConfig(car_id="leader", role="leader",
                       initial=InitialState(R, 0.0, math.pi / 2, R * W))
    follower = CarConfig(car_id="f1", role="follower", follows="leader", delay_s=delay_s,
                         follower=FollowerOptions(use_disturbance=use_disturbance))
    return SimConfig(
        cars=(leader, follower),
        reference=ReferenceConfig(kind="circle"),
        timing=TimingConfig(duration_s=DURATION, control_rate_hz=rate_hz, publish_rate_hz=100.0,
                            rk4_substeps=substeps),
    )


def local_error(res: SimResult, follower: str = "f1", pred: str = "leader") -> tuple:
    """(t, |p_F(t) - p_pred(t - T)|) from the true positions, for t >= T (the follower's T)."""
    F, P = res.telemetry[follower], res.telemetry[pred]
    delay = next(c.delay_s for c in res.config.cars if c.car_id == follower)
    t = F["t_s"]
    m = t >= delay - 1e-12
    tq = t[m] - delay
    px = np.interp(tq, P["t_s"], P["x_m"])
    py = np.interp(tq, P["t_s"], P["y_m"])
    return t[m], np.hypot(F["x_m"][m] - px, F["y_m"][m] - py)


def steady(res: SimResult) -> np.ndarray:
    t, e = local_error(res)
    return e[(t >= WINDOW[0]) & (t < WINDOW[1])]


@pytest.fixture(scope="module")
def runs() -> dict[str, SimResult]:
    return {
        "1k": simulate(circle_config(1000.0)),
        "1k_rk2": simulate(circle_config(1000.0, substeps=2)),
        "200": simulate(circle_config(200.0)),
        "1k_z0": simulate(circle_config(1000.0, use_disturbance=False)),
        "200_z0": simulate(circle_config(200.0, use_disturbance=False)),
        "200_T1.3": simulate(circle_config(200.0, delay_s=1.3)),
    }


def _pred(rate_hz: float, use_z: bool) -> float:
    cfg = circle_config(rate_hz, use_disturbance=use_z).cars[1]
    return predicted_circle_error(R, W, T, loop_gains(cfg), 1.0 / rate_hz)


def test_leader_is_exactly_on_the_circle(runs):
    L = runs["1k"].telemetry["leader"]
    e = np.hypot(L["x_m"], L["y_m"]) - R
    t = L["t_s"]
    assert np.max(np.abs(e[t >= WINDOW[0]])) < 1e-9


@pytest.mark.parametrize("key,rate", [("1k", 1000.0), ("200", 200.0)])
def test_steady_circle_error_matches_sampled_data_prediction(runs, key, rate):
    e = steady(runs[key])
    pred = _pred(rate, True)
    print(f"\n{key}: measured mean {e.mean():.6e} m (min {e.min():.6e}, max {e.max():.6e}), "
          f"predicted {pred:.6e} m, rel diff {e.mean() / pred - 1:+.2e}")
    # Steady: constant magnitude on the circle.
    assert (e.max() - e.min()) < 2e-3 * pred
    # Measured +7.0e-6 (1 kHz), -7.4e-6 (200 Hz); 1e-4 is a margin of 13x (was 2e-3).
    assert abs(e.mean() / pred - 1.0) < 1e-4


def test_rate_changes_error_as_predicted(runs):
    # 1 kHz vs 200 Hz: the measured ratio equals the predicted ratio (both ~13x).
    meas = steady(runs["200"]).mean() / steady(runs["1k"]).mean()
    pred = _pred(200.0, True) / _pred(1000.0, True)
    print(f"\nerror ratio 200 Hz / 1 kHz: measured {meas:.4f}, predicted {pred:.4f}")
    assert abs(meas / pred - 1.0) < 2e-4  # measured -1.4e-5 (was 3e-3)
    assert meas > 5.0


@pytest.mark.parametrize("key,rate", [("1k_z0", 1000.0), ("200_z0", 200.0)])
def test_without_disturbance_estimation_error_is_thousands_of_times_larger(runs, key, rate):
    e0 = steady(runs[key])
    e = steady(runs["1k" if rate == 1000.0 else "200"])
    pred0 = _pred(rate, False)
    ratio = e0.mean() / e.mean()
    print(f"\n{key}: z = 0 error {e0.mean():.6e} m (predicted {pred0:.6e}), "
          f"GPI error {e.mean():.6e} m, ratio {ratio:.0f}")
    assert abs(e0.mean() / pred0 - 1.0) < 2e-3  # measured +6.2e-4, +5.3e-4 (was 1e-2)
    assert ratio > (10000.0 if rate == 1000.0 else 1000.0)


def test_halving_the_rk4_substep_changes_steady_error_at_round_off_only(runs):
    e1 = steady(runs["1k"])
    e2 = steady(runs["1k_rk2"])
    diff = float(np.max(np.abs(e1 - e2)))
    print(f"\nsubstep halving: max |delta e| = {diff:.3e} m (error {e1.mean():.3e} m)")
    assert diff < 1e-10


def test_continuous_prediction_and_loop_properties():
    g = loop_gains(circle_config(1000.0).cars[1])
    cont = predicted_circle_error(R, W, T, g)
    assert 2e-5 < cont < 1e-4  # ~4.0e-5 m: docs/equations.md's "same order" as the 1 kHz value
    # Continuous closed loop: controller poles at -2 (double), observer poles near -20.
    poles = closed_loop_poles(g)
    assert np.all(poles.real < 0.0)
    assert np.sum(np.abs(poles + 2.0) < 1e-3) == 2
    # Discrete loop stable at 1 kHz and at 100 Hz.
    assert np.max(np.abs(closed_loop_poles(g, 1e-3))) < 1.0
    assert np.max(np.abs(closed_loop_poles(g, 1e-2))) < 1.0
    # |H| peaks above 1 near 16 rad/s (not strictly string stable).
    w = np.linspace(1.0, 40.0, 800)
    mags = np.array([abs(H_continuous(g, x)) for x in w])
    assert mags.max() > 1.0
    assert 12.0 < w[np.argmax(mags)] < 20.0
    with pytest.raises(ValueError):
        predicted_circle_error(-1.0, W, T, g)


def test_the_delay_does_not_enter_the_steady_local_error(runs):
    """The follower tracks the delayed path, so T only shifts its reference in time: at T = 1.3 s
    the harness's steady local error is the same prediction as at T = 0.5 s."""
    e13, e05 = steady(runs["200_T1.3"]), steady(runs["200"])
    pred = _pred(200.0, True)
    assert abs(e13.mean() / pred - 1.0) < 1e-4  # the bound of the T = 0.5 s test above
    assert abs(e13.mean() / e05.mean() - 1.0) < 2e-4
