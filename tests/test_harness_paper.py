"""The paper's scenario (section IV, docs/equations.md) in the one-process harness.

paper_blend reference, leader (2.3, -0.3, pi/2 - 0.3, 0.4), follower by the offset rule,
T = 0.5 s, 40 s, 1 kHz control, 100 Hz publish. Errors from the true positions:
leader |p_L(t) - p*(t)|, follower |p_F(t) - p_L(t - T)| (local = global for k = 1), in the
windows after the clutch [eps, end], the last 10 s and the blend [15 + kT, 20 + kT].

Bounds, none taken from this code's output: after the clutch, the designed decay rate of the
error dynamics and the start offset; the steady values against the linear prediction and
round-off; in the blend, the follower's error against the linear sampled-data loop
(``agents.linear_model``) driven by the leader's path, and the leader's error by its order in dt
(a held-input error: halving dt halves it).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agents.config import (
    CarConfig,
    InitialState,
    LeaderOptions,
    ReferenceConfig,
    SimConfig,
    TimingConfig,
)
from agents.control_output import MODE_TRACK
from agents.harness import SimResult, default_paper_config, simulate
from agents.linear_model import loop_gains, predicted_circle_error, sampled_state_space
from agents.references import make_reference

T = 0.5
EPS = 2.5
END = 40.0


def _stats(t: np.ndarray, e: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    m = (t >= lo) & (t <= hi)
    return float(np.sqrt(np.mean(e[m] ** 2))), float(np.max(e[m]))


def leader_error(res: SimResult) -> tuple[np.ndarray, np.ndarray]:
    L = res.telemetry["leader"]
    ref = make_reference(res.config.reference)
    ps = np.array([ref.evaluate(t).p for t in L["t_s"]])
    return L["t_s"], np.hypot(L["x_m"] - ps[:, 0], L["y_m"] - ps[:, 1])


def follower_error(res: SimResult, delay: float = T) -> tuple[np.ndarray, np.ndarray]:
    F, L = res.telemetry["f1"], res.telemetry["leader"]
    t = F["t_s"]
    m = t >= delay - 1e-12
    px = np.interp(t[m] - delay, L["t_s"], L["x_m"])
    py = np.interp(t[m] - delay, L["t_s"], L["y_m"])
    return t[m], np.hypot(F["x_m"][m] - px, F["y_m"][m] - py)


@pytest.fixture(scope="module")
def paper() -> SimResult:
    return simulate(default_paper_config())


@pytest.fixture(scope="module")
def table(paper) -> dict[str, tuple[float, float]]:
    tl, el = leader_error(paper)
    tf, ef = follower_error(paper)
    out = {
        "leader after clutch": _stats(tl, el, EPS, END),
        "leader last 10 s": _stats(tl, el, END - 10.0, END),
        "leader blend": _stats(tl, el, 15.0, 20.0),
        "follower after clutch": _stats(tf, ef, EPS, END),
        "follower last 10 s": _stats(tf, ef, END - 10.0, END),
        "follower blend": _stats(tf, ef, 15.0 + T, 20.0 + T),
    }
    print("\npaper scenario (RMS m, max m):")
    for k, (rms, mx) in out.items():
        print(f"  {k:24s} rms {rms:.4e}  max {mx:.4e}")
    return out


def test_config_is_the_paper_scenario(paper):
    cfg = paper.config
    assert cfg.reference.kind == "paper_blend"
    assert cfg.timing.duration_s == 40.0 and cfg.timing.control_rate_hz == 1000.0
    assert cfg.timing.publish_rate_hz == 100.0
    f = cfg.cars[1].initial
    assert (round(f.x_m, 3), round(f.y_m, 3), round(f.theta_rad, 3), f.v_mps) == (
        2.541, -0.791, 0.971, 0.32)
    assert len(paper.telemetry["f1"]["t_s"]) == 40000
    # 100 Hz over the pre-roll and the run, every sample delivered once, ideal link.
    link = paper.links[("leader", "f1")]
    assert np.all(link["dropped"] == 0) and np.all(link["injected_delay_s"] == 0.0)
    assert np.allclose(np.diff(link["t_source_s"]), 0.01)
    assert paper.history_outcomes["f1"]["accepted"] == len(link["seq"])


WN_C = 2.0  # rad/s: the designed error dynamics (s + 2)^2 (k1 = 4, k0 = 4), once c = 1


def _converges_at_the_design_rate(t: np.ndarray, e: np.ndarray) -> None:
    """After the clutch the error never exceeds the start offset, and it decays at least as the
    designed loop does: a critically damped pair at -wn_c shrinks an error by
    (1 + wn_c d) exp(-wn_c d) in d seconds (a factor 2 left for the observer's own transient)."""
    assert float(np.max(e[t >= EPS])) < float(e[0])
    d = 5.0
    peak = float(np.max(e[(t >= EPS) & (t < EPS + 1.0)]))
    later = float(np.max(e[(t >= EPS + 1.0 + d) & (t < 15.0)]))  # before the blend starts
    assert later < 2.0 * (1.0 + WN_C * d) * math.exp(-WN_C * d) * peak


@pytest.fixture(scope="module")
def leader_half_dt(paper) -> tuple[float, float]:
    """The leader alone at twice the control rate, up to the blend's end: (RMS, max) there."""
    cfg = paper.config
    tm = cfg.timing
    fast = replace(cfg, cars=cfg.cars[:1],
                   timing=replace(tm, control_rate_hz=2.0 * tm.control_rate_hz, duration_s=20.0))
    return _stats(*leader_error(simulate(fast)), 15.0, 20.0)


def test_leader_converges_to_its_reference(paper, table, leader_half_dt):
    _converges_at_the_design_rate(*leader_error(paper))
    # In the blend the reference's curvature changes and the error is the held input's: the law
    # is exact in continuous time and (a, w) is held over a tick, so the error is first order
    # in dt. Halving dt must halve it (2 +- 5 %: the O(dt^2) rest is of relative order
    # omega dt = 5e-4); an error of the law (a wrong feedforward or gain) would not scale.
    rms, mx = table["leader blend"]
    rms2, mx2 = leader_half_dt
    assert abs(rms / rms2 - 2.0) < 0.1 and abs(mx / mx2 - 2.0) < 0.1, (rms, rms2, mx, mx2)
    assert mx < 1e-2 * float(leader_error(paper)[1][0])  # and small against the start offset
    rms, mx = table["leader last 10 s"]
    assert mx < 1e-10  # observer on the tracking error: round-off (measured ~3e-12)


def _linear_follower_error(res: SimResult, t_start: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, |e|) of the linear sampled-data loop (``sampled_state_space``, per axis) driven by the
    leader's true path T late, from t_start (on the path at rest in the error coordinates; the
    mismatch of the observer's state decays by (1 + 2 d) e^(-2 d) after d seconds)."""
    F, L = res.telemetry["f1"], res.telemetry["leader"]
    t = F["t_s"]
    dt = 1.0 / res.config.timing.control_rate_hz
    Ad, Bd, C = sampled_state_space(loop_gains(res.config.cars[1]), dt)
    k0 = int(np.searchsorted(t, t_start))
    e = np.zeros((t.size - k0, 2))
    for ax, col in enumerate(("x_m", "y_m")):
        r = np.interp(t - T, L["t_s"], L[col])
        X = np.zeros(Ad.shape[0])
        X[0], X[1] = r[k0], (r[k0 + 1] - r[k0 - 1]) / (2.0 * dt)
        for k in range(k0, t.size):
            e[k - k0, ax] = C @ X - r[k]
            X = Ad @ X + Bd * r[k]
    return t[k0:], e


def test_follower_tracks_the_leaders_path_half_a_second_late(paper, table):
    _converges_at_the_design_rate(*follower_error(paper))
    # In the blend: the error is the linear loop's response to the leader's changing path,
    # point by point within 1 % of its peak (what the model leaves out, the reconstruction fit's
    # error and the rotation of the held acceleration within a tick, is of relative order
    # omega dt = 5e-4 and less). 10 s after the start of the model its own transient is < 1e-8.
    t_lin, e_lin = _linear_follower_error(paper, EPS)
    F, L = paper.telemetry["f1"], paper.telemetry["leader"]
    k0 = F["t_s"].size - t_lin.size
    e_car = np.column_stack([
        F[c][k0:] - np.interp(t_lin - T, L["t_s"], L[c]) for c in ("x_m", "y_m")])
    blend = (t_lin >= 15.0 + T) & (t_lin <= 20.0 + T)
    peak_lin = float(np.max(np.hypot(*e_lin[blend].T)))
    gap = float(np.max(np.hypot(*(e_car - e_lin)[blend].T)))
    assert gap < 1e-2 * peak_lin, (gap, peak_lin)
    _, mx = table["follower blend"]
    assert abs(mx / peak_lin - 1.0) < 1e-2
    rms, mx = table["follower last 10 s"]
    g = loop_gains(paper.config.cars[1])
    pred = predicted_circle_error(4.0, 0.5, T, g, 1e-3)
    assert abs(mx / pred - 1.0) < 5e-3 and abs(rms / pred - 1.0) < 5e-3
    # It is the path 0.5 s late, not 0.4 s or 0.6 s late (those are ~0.2 m off).
    for d in (0.4, 0.6):
        tf, ef = follower_error(paper, d)
        assert np.min(ef[tf >= 30.0]) > 1000 * mx


def test_no_guard_acts_and_modes_stay_track(paper):
    for cid in ("leader", "f1"):
        g = paper.guards[cid]
        assert g == {"s_min": 0, "reversal": 0, "saturation": 0, "stale_ticks": 0,
                     "rest_entries": 0, "resumes": 0}, (cid, g)
        assert np.all(paper.telemetry[cid]["mode"] == MODE_TRACK)
    assert np.all(paper.telemetry["f1"]["stale"] == 0)
    c = paper.telemetry["f1"]["clutch"]
    t = paper.telemetry["f1"]["t_s"]
    assert c[0] == 0.0 and np.all(c[t >= EPS] == 1.0)


def test_deterministic(paper):
    again = simulate(default_paper_config(duration_s=3.0))
    for col in ("x_m", "y_m", "a_mps2", "w_radps"):
        assert np.array_equal(again.telemetry["f1"][col], paper.telemetry["f1"][col][:3000])


def _leader_circle(observer_on: str) -> float:
    leader = CarConfig(car_id="leader", role="leader",
                       initial=InitialState(4.0, 0.0, math.pi / 2, 2.0),
                       leader=LeaderOptions(observer_on=observer_on))
    cfg = SimConfig(cars=(leader,), reference=ReferenceConfig(kind="circle"),
                    timing=TimingConfig(duration_s=12.0))
    t, e = leader_error(simulate(cfg))
    return float(np.max(e[t >= 9.0]))


def test_leader_steady_error_observer_on_tracking_error_vs_position():
    e_err = _leader_circle("tracking_error")
    e_pos = _leader_circle("position")
    print(f"\nleader steady circle error: tracking_error {e_err:.3e} m, position {e_pos:.3e} m")
    assert e_err < 1e-10  # round-off
    assert 1e-4 < e_pos < 1e-2  # "of the order of a millimetre" at 1 kHz
    # Tighter: the linear sampled-data prediction 8.32e-4 m (tests/test_linear_independent.py)
    # x [0.8, 1.2]; measured 7.90e-4 m (ratio 0.950, the within-tick rotation of the car's
    # acceleration that this law, without z1, cannot absorb).
    assert 0.8 * 8.32e-4 < e_pos < 1.2 * 8.32e-4
