"""The paper's scenario (section IV, design notes) in the one-process harness.

paper_blend reference, leader (2.3, -0.3, pi/2 - 0.3, 0.4), follower by the offset rule,
T = 0.5 s, 40 s, 1 kHz control, 100 Hz publish. Errors from the true positions:
leader |p_L(t) - p*(t)|, follower |p_F(t) - p_L(t - T)| (local = global for k = 1), in the
windows after the clutch [eps, end], the last 10 s and the blend [15 + kT, 20 + kT].

Bounds: after the clutch, the designed decay rate of the error dynamics and the start offset;
the steady values against the linear prediction and round-off. The blend windows still use the
measured values (printed by ``pytest -s``) times about 1.5.
"""

from __future__ import annotations

import math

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
from agents.linear_model import loop_gains, predicted_circle_error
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


def test_leader_converges_to_its_reference(paper, table):
    _converges_at_the_design_rate(*leader_error(paper))
    rms, mx = table["leader blend"]
    assert rms < 1.1e-4 and mx < 1.9e-4  # measured 7.27e-5, 1.25e-4
    rms, mx = table["leader last 10 s"]
    assert mx < 1e-10  # observer on the tracking error: round-off (measured ~3e-12)


def test_follower_tracks_the_leaders_path_half_a_second_late(paper, table):
    _converges_at_the_design_rate(*follower_error(paper))
    rms, mx = table["follower blend"]
    assert rms < 1.03e-3 and mx < 1.4e-3  # measured 6.84e-4, 9.27e-4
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
