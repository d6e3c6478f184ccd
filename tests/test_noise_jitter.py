"""Link impairment (jitter, loss, long delay, outage) and sensor noise in the harness.

Jitter below T - half_window_s cannot change the fit around t - T (every sample it needs has
arrived); a second case delays samples past that (stale ticks, bounded degradation) and a third
shows that a history stamping samples with their receive times would be three decades worse.

Durations are shortened to keep this file fast (each assertion needs only the part it names):
circle runs of 10-16 s (leader starting on the circle of radius 4 m at 0.5 rad/s, follower by
the offset rule) and paper-scenario runs of 12 s for the noise (the low-speed start is where
noise makes the paper's follower reverse and diverge).

Robust options for 1 cm noise (found by measurement; every one of them was needed in some seed):
``m_from = "unclutched"``, observer (s + 10)^5 instead of (s + 20)^5 (the researcher's lever:
bandwidth), a +-0.25 s reconstruction window instead of +-0.05 s (most of the noise enters
through the predecessor's samples) and actuator limits v_min 0.05 m/s, |w| <= 3 rad/s,
|a| <= 3 m/s^2 (counted as saturation). With the paper's options all three seeds diverged
(10^50+ m) and with only unclutched + a speed floor one of three did.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import agents.harness as harness
import agents.schedule as schedule
from agents.config import (
    ActuatorLimits,
    CarConfig,
    FollowerOptions,
    InitialState,
    ObserverDesign,
    ReconstructionOptions,
    ReferenceConfig,
    SimConfig,
    TimingConfig,
)
from agents.control_output import MODE_REST, MODE_STALE, MODE_TRACK
from agents.delayed_reference import PositionSample
from agents.harness import SimResult, default_paper_config, simulate
from bus.impairment import BernoulliLoss, ImpairmentConfig, LinkImpairment, UniformJitter

T = 0.5
EPS = 2.5
ROBUST = dict(
    follower=FollowerOptions(m_from="unclutched"),
    observer=ObserverDesign(wn_radps=10.0, p_radps=10.0),
    reconstruction=ReconstructionOptions(half_window_s=0.25),
    limits=ActuatorLimits(v_min_mps=0.05, w_max_radps=3.0, a_max_mps2=3.0),
)


def circle_config(duration: float, **follower_kw) -> SimConfig:
    leader = CarConfig(car_id="leader", role="leader",
                       initial=InitialState(4.0, 0.0, math.pi / 2, 2.0))
    follower = CarConfig(car_id="f1", role="follower", follows="leader", delay_s=T,
                         **follower_kw)
    return SimConfig(cars=(leader, follower), reference=ReferenceConfig(kind="circle"),
                     timing=TimingConfig(duration_s=duration))


def local_error(res: SimResult) -> tuple[np.ndarray, np.ndarray]:
    F, L = res.telemetry["f1"], res.telemetry["leader"]
    t = F["t_s"]
    m = t >= T - 1e-12
    px = np.interp(t[m] - T, L["t_s"], L["x_m"])
    py = np.interp(t[m] - T, L["t_s"], L["y_m"])
    return t[m], np.hypot(F["x_m"][m] - px, F["y_m"][m] - py)


def window(t, e, lo, hi=math.inf) -> tuple[float, float]:
    m = (t >= lo) & (t <= hi)
    return float(np.sqrt(np.mean(e[m] ** 2))), float(np.max(e[m]))


# ------------------------------------------------------------------------- jitter and loss
@pytest.fixture(scope="module")
def jitter_pair() -> tuple[SimResult, SimResult]:
    cfg = circle_config(10.0)
    clean = simulate(cfg)
    imp = ImpairmentConfig(jitter=UniformJitter(low_s=0.0, high_s=0.04),
                           loss=BernoulliLoss(p=0.05))
    lossy = simulate(cfg, {("leader", "f1"): LinkImpairment(imp, seed=7)})
    return clean, lossy


def test_jitter_and_loss_keep_follower_error_within_1_5x(jitter_pair):
    clean, lossy = jitter_pair
    link = lossy.links[("leader", "f1")]
    loss = float(np.mean(link["dropped"]))
    d = link["injected_delay_s"][link["dropped"] == 0]
    assert 0.03 < loss < 0.07 and d.min() >= 0.0 and d.max() <= 0.04
    assert np.all(np.isnan(link["t_receive_s"][link["dropped"] == 1]))
    ok = (link["dropped"] == 0) & np.isfinite(link["t_receive_s"])
    assert np.allclose(link["t_receive_s"][ok],
                       link["t_source_s"][ok] + link["injected_delay_s"][ok])
    in_flight = (link["dropped"] == 0) & np.isnan(link["t_receive_s"])  # due after the end
    assert np.all(link["t_source_s"][in_flight] > 10.0 - 0.041)
    tc, ec = local_error(clean)
    tl, el = local_error(lossy)
    for lo, hi in ((EPS, math.inf), (8.0, math.inf)):
        rc, mc = window(tc, ec, lo, hi)
        rl, ml = window(tl, el, lo, hi)
        print(f"\n[{lo}, end]: clean rms {rc:.4e} max {mc:.4e}; jitter+loss rms {rl:.4e} "
              f"max {ml:.4e}; ratios {rl / rc:.6f}, {ml / mc:.6f}")
        assert rl < 1.5 * rc and ml < 1.5 * mc
        # The mechanism: the fit around t - T needs samples up to t - T + half_window, sent at
        # least T - half_window = 0.45 s before the tick; 40 ms of jitter cannot delay them past
        # it, so only the 5 % loss changes the fit set, and on a noise-free circle removing one
        # of ~11 points changes nothing measurable (measured |ratio - 1| <= 6e-6).
        assert abs(rl / rc - 1.0) < 1e-4 and abs(ml / mc - 1.0) < 1e-4
    g = lossy.guards["f1"]
    assert g["stale_ticks"] == 0 and g["rest_entries"] == 0  # 40 ms << T: never stale
    assert lossy.history_outcomes["f1"]["reordered"] > 0  # the jitter did reorder samples


def reference_error(res: SimResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, |p_L(t - T) reconstructed - true|, stale flag) for t >= 1 s (leader noise-free)."""
    F, L = res.telemetry["f1"], res.telemetry["leader"]
    t = F["t_s"]
    m = t >= 1.0
    px = np.interp(t[m] - T, L["t_s"], L["x_m"])
    py = np.interp(t[m] - T, L["t_s"], L["y_m"])
    return t[m], np.hypot(F["ref_x_m"][m] - px, F["ref_y_m"][m] - py), F["stale"][m]


def test_late_samples_past_T_minus_half_window_degrade_the_error_boundedly(jitter_pair):
    # Fixed 0.47 s + uniform [0, 0.06] s: every sample arrives later than T - half_window =
    # 0.45 s after it was sent, about half later than T itself. The two-sided fit never has its
    # right half, and whenever no sample newer than t - T has arrived the history extrapolates
    # (quadratic, up to ~30 ms here): stale ticks.
    clean, _ = jitter_pair
    imp = ImpairmentConfig(delay_s=0.47, jitter=UniformJitter(low_s=0.0, high_s=0.06),
                           loss=BernoulliLoss(p=0.05))
    late = simulate(circle_config(10.0), {("leader", "f1"): LinkImpairment(imp, seed=7)})
    link = late.links[("leader", "f1")]
    d = link["injected_delay_s"][link["dropped"] == 0]
    assert d.min() > T - 0.05 and d.max() > T
    F = late.telemetry["f1"]
    g = late.guards["f1"]
    n_stale = int(np.sum(F["mode"] == MODE_STALE))
    print(f"\nlate samples: {n_stale} stale ticks of {len(F['t_s'])}, guards {g}")
    # Measured 4523 of 10000 stale ticks, never long enough to rest.
    assert g["stale_ticks"] == n_stale > 1000 and g["rest_entries"] == 0
    assert np.all(F["mode"] != MODE_REST)
    # The reconstruction itself: extrapolated (stale) ticks are far worse than the clean fit
    # (measured max 5.1e-5 m vs 7.5e-9 m clean), fresh ticks on the incomplete, reordered set
    # stay close to it (measured 2.7e-8 m).
    _, rc_err, _ = reference_error(clean)
    _, r_err, stale = reference_error(late)
    r_stale, r_fresh = float(r_err[stale == 1].max()), float(r_err[stale == 0].max())
    print(f"reference error: clean max {rc_err.max():.3e} m, stale max {r_stale:.3e} m, "
          f"fresh max {r_fresh:.3e} m")
    assert r_stale > 1000.0 * float(rc_err.max()) and r_stale < 1e-4
    assert r_fresh < 1e-7
    # The follower filters it: the steady error grows by 20 % (measured rms ratio 1.201 over
    # [8, end], max ratio 0.986); asserted: larger by > 10 %, bounded by 1.5x.
    tc, ec = local_error(clean)
    tl, el = local_error(late)
    rc, mc = window(tc, ec, 8.0)
    rl, ml = window(tl, el, 8.0)
    print(f"[8, end]: clean rms {rc:.4e} max {mc:.4e}; late rms {rl:.4e} max {ml:.4e}; "
          f"ratios {rl / rc:.3f}, {ml / mc:.3f}")
    assert 1.1 * rc < rl < 1.5 * rc and ml < 1.5 * mc


def test_reconstruction_uses_source_times(jitter_pair, monkeypatch):
    # The same link (jitter [0, 40 ms], 5 % loss, same seed), but every sample stamped with its
    # receive time as its source time, as a history that ignored t_source would see it. The
    # 1.5x bound of the jitter test is then broken by three decades: it is meaningful.
    clean, lossy = jitter_pair
    monkeypatch.setattr(schedule, "PositionSample",  # where the links make samples
                        lambda seq, t_src, t_rcv, x, y: PositionSample(seq, t_rcv, t_rcv, x, y))
    imp = ImpairmentConfig(jitter=UniformJitter(low_s=0.0, high_s=0.04),
                           loss=BernoulliLoss(p=0.05))
    wrong = harness.simulate(circle_config(10.0), {("leader", "f1"): LinkImpairment(imp, seed=7)})
    # The patch took effect: in receive order nothing is out of order any more.
    assert wrong.history_outcomes["f1"]["reordered"] == 0
    assert lossy.history_outcomes["f1"]["reordered"] > 0
    tc, ec = local_error(clean)
    tl, el = local_error(lossy)
    tw, ew = local_error(wrong)
    rc, _ = window(tc, ec, 8.0)
    rl, _ = window(tl, el, 8.0)
    rw, mw = window(tw, ew, 8.0)
    print(f"\n[8, end] rms: clean {rc:.4e}, source times {rl:.4e}, receive times {rw:.4e} m "
          f"({rw / rc:.0f}x; max {mw:.4e} m)")
    # Measured 2553x (4.4e-2 m: the mean 20 ms of jitter at 2 m/s, plus its spread).
    assert rl < 1.5 * rc and rw > 1000.0 * rc


# ------------------------------------------------------------------- delay > T, outage
def test_delay_longer_than_T_tracks_the_extrapolated_reference():
    cfg = circle_config(10.0)
    res = simulate(cfg, {("leader", "f1"): LinkImpairment(ImpairmentConfig(delay_s=0.55),
                                                          seed=1)})
    F = res.telemetry["f1"]
    g = res.guards["f1"]
    # Newest sample 50-60 ms before t - T: within the 0.1 s horizon, stale every tick.
    assert np.all(F["mode"] == MODE_STALE) and np.all(F["stale"] == 1)
    assert g["stale_ticks"] == len(F["t_s"]) and g["rest_entries"] == 0
    t, e = local_error(res)
    rms, mx = window(t, e, 8.0)
    print(f"\ndelay 0.55 s > T: steady local error rms {rms:.4e} max {mx:.4e} m")
    assert mx < 1e-3  # extrapolating 50-60 ms of a quadratic fit: ~1e-4 m (measured)


OUTAGE = (3.0, 7.0)
OUTAGE_OPTIONS = dict(follower=FollowerOptions(m_from="unclutched"),
                      limits=ActuatorLimits(v_min_mps=0.0))


@pytest.fixture(scope="module")
def outage() -> SimResult:
    # A slower circle (0.1 rad/s, 0.4 m/s) so the car can come to rest within the outage and
    # the gap it has to close after the resume stays ~1.4 m. Robust options (unclutched M, a
    # speed floor at 0): with the paper's options the car reverses at the rest entry and, at
    # 0.5 rad/s and unclutched M without the floor, it diverged after the resume (measured).
    leader = CarConfig(car_id="leader", role="leader",
                       initial=InitialState(4.0, 0.0, math.pi / 2, 0.4))
    # The follower starts on its reference (the leader's pre-roll line at -T), so it is
    # tracking at full speed when the outage begins.
    follower = CarConfig(car_id="f1", role="follower", follows="leader", delay_s=T,
                         initial=InitialState(4.0, -0.2, math.pi / 2, 0.4), **OUTAGE_OPTIONS)
    cfg = SimConfig(cars=(leader, follower),
                    reference=ReferenceConfig(kind="circle", params=(("omega_radps", 0.1),)),
                    timing=TimingConfig(duration_s=15.0))
    link = LinkImpairment(ImpairmentConfig(outages=(OUTAGE,)), seed=1)
    return simulate(cfg, {("leader", "f1"): link})


def test_outage_stale_then_rest_then_resume(outage):
    F = outage.telemetry["f1"]
    t, mode = F["t_s"], F["mode"]
    g = outage.guards["f1"]
    t0, t1 = OUTAGE
    print(f"\noutage [{t0}, {t1}) s: guards {g}")
    # Newest sample 2.99 s: stale once t - T > 2.99 (the law on the extrapolated reference, then
    # the coast once it is held), rest after stale_timeout 0.5 s more; the history does not fit
    # across the 4 s gap (max_gap_s), so the reference is fresh again when t - T reaches the
    # first sample after the outage (7.0 s): resume at t1 + T.
    stale_t = t[mode == MODE_STALE]
    rest_t = t[mode == MODE_REST]
    assert abs(stale_t.min() - (t0 - 0.01 + T)) < 2e-3
    assert abs(stale_t.max() - (t0 - 0.01 + T + 0.5)) < 2e-3
    assert abs(rest_t.min() - (t0 - 0.01 + T + 0.5)) < 3e-3
    assert abs(rest_t.max() - (t1 + T)) < 2e-3
    assert np.all(mode[t >= t1 + T + 0.002] == MODE_TRACK)
    assert np.all(mode[t < t0 - 0.01 + T] == MODE_TRACK)
    assert g["rest_entries"] == 1 and g["resumes"] == 1
    assert g["stale_ticks"] == int(np.sum(mode == MODE_STALE))
    # In rest: along the current path (one curvature w / v for the whole stop, here 0.22 1/m:
    # the car was still converging onto the 4 m circle; lateral acceleration v w within the
    # 2 m/s^2 bound), decelerating at most rest_decel, never speeding up, and (nearly) at rest
    # before the reference returns.
    rest = mode == MODE_REST
    v_r, w_r = F["v_mps"][rest], F["w_radps"][rest]
    kappa = w_r[v_r > 1e-3] / v_r[v_r > 1e-3]
    print(f"curvature in rest {kappa.min():.4f}..{kappa.max():.4f} 1/m")
    assert np.ptp(kappa) < 1e-2 * abs(kappa[0]) and 0.1 < kappa[0] < 0.3  # measured 2.8e-3
    assert np.all(np.abs(v_r * w_r) <= 2.0)
    assert np.all(F["a_mps2"][rest] >= -0.5 - 1e-12) and np.all(F["a_mps2"][rest] <= 0.0)
    assert np.all(np.diff(v_r) <= 1e-12)
    v_entry = v_r[0]
    v_end = F["v_mps"][(t > t1 + T - 0.1) & (t < t1 + T)]
    print(f"speed at the rest entry {v_entry:.3f} m/s, just before the reference returns "
          f"{v_end.max():.2e} m/s")
    assert np.all(v_end < 0.02) and v_end.max() < 0.05 * v_entry
    # The clutch restarts at the resume.
    c = F["clutch"]
    k = np.searchsorted(t, t1 + T)
    assert c[k] < 1e-6 and np.all(c[t >= t1 + T + 2.6] == 1.0)


def test_outage_resumed_follower_converges_again(outage):
    t, e = local_error(outage)
    gap = window(t, e, 6.0, 7.0)[1]
    end = window(t, e, 14.0)[1]
    print(f"\nlocal error at rest {gap:.3f} m, in the last second {end:.4e} m")
    assert gap > 0.5  # the leader drove on (measured 0.98 m: the follower coasted 0.5 s)
    assert end < 1e-3  # measured 1.5e-4 m, still converging at the controller's rate
    assert np.all(outage.telemetry["f1"]["v_mps"] >= 0.0)


# ------------------------------------------------------------------------------- noise
def noisy_paper(noise_m: float, seed: int, robust: bool) -> SimConfig:
    base = default_paper_config(duration_s=12.0)
    leader, follower = base.cars
    fol_kw = ROBUST if robust else {}
    return replace(base, seed=seed, cars=(
        replace(leader, sensor_noise_std_m=noise_m),
        replace(follower, sensor_noise_std_m=noise_m, **fol_kw),
    ))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_1cm_noise_robust_options_no_reversal_no_divergence(seed):
    res = simulate(noisy_paper(0.01, seed, robust=True))
    t, e = local_error(res)
    F = res.telemetry["f1"]
    g = res.guards["f1"]
    rms, mx = window(t, e, EPS)
    rms_end, mx_end = window(t, e, 9.0)
    print(f"\n1 cm, seed {seed}: local rms {rms:.4f} max {mx:.4f} m after eps; last 3 s rms "
          f"{rms_end:.4f} max {mx_end:.4f} m; min v {F['v_mps'].min():.3f}; guards {g}")
    # Never reverses: the true path advances along the heading at every tick (from positions).
    step = (np.diff(F["x_m"]) * np.cos(F["theta_rad"][:-1])
            + np.diff(F["y_m"]) * np.sin(F["theta_rad"][:-1]))
    assert np.all(step > 0.0)
    assert mx < 0.1 and mx_end < 0.03  # measured (20 s runs) max ~0.05, last 5 s ~0.015
    # The guards, recomputed here from the logged inputs and estimates, act exactly where the
    # car flagged them, and the car's counters count them. ROBUST: m_from = "unclutched"
    # (M from v = e2_hat + r'), s_min 0.1 m/s, |w| <= 3 rad/s, |a| <= 3 m/s^2, v >= 0.05 m/s.
    a, w, v = F["a_mps2"], F["w_radps"], F["v_mps"]
    dt = 1.0 / res.config.timing.control_rate_hz
    sat = (np.abs(w) > 3.0) | (np.abs(a) > 3.0) | (np.clip(a, -3.0, 3.0) < (0.05 - v) / dt)
    vx, vy = F["e2x_hat"] + F["ref_dx_mps"], F["e2y_hat"] + F["ref_dy_mps"]
    s_min = np.hypot(vx, vy) < 0.1
    reversal = vx * F["ref_dx_mps"] + vy * F["ref_dy_mps"] < 0.0
    for name, mine in (("saturation", sat), ("s_min", s_min), ("reversal", reversal)):
        np.testing.assert_array_equal(F[f"guard_{name}"] != 0, mine, err_msg=name)
        assert g[name] == int(np.sum(mine)), name
    assert g["saturation"] > 0  # the limits do act under 1 cm noise
    L = res.telemetry["leader"]
    assert L["v_mps"].min() > 0.0 and np.all(np.isfinite(L["x_m"]))


def test_1mm_noise_paper_options_stays_within_a_few_mm():
    res = simulate(noisy_paper(0.001, 1, robust=False))
    t, e = local_error(res)
    rms, mx = window(t, e, 9.0)
    F = res.telemetry["f1"]
    print(f"\n1 mm, paper options: last 3 s local rms {rms:.4e} max {mx:.4e} m; "
          f"min v {F['v_mps'].min():.3f}; guards {res.guards['f1']}")
    assert F["v_mps"].min() > 0.0
    assert mx < 5e-3
