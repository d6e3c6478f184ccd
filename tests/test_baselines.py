"""The baselines from the literature: each one's published property, and each one in the car.

- Kanayama et al. (1990): along the kinematic closed loop on a feasible reference, the Lyapunov
  function V = (x_e^2 + y_e^2) / 2 + (1 - cos th_e) / K_y decreases, with the paper's
  V' = -K_x x_e^2 - v_r K_th sin^2(th_e) / K_y.
- De Luca, Oriolo, Vendittelli (DFL + PD): on the true state, the tracking error of the
  dynamically extended unicycle obeys e'' + k_d e' + k_p e = 0 exactly.
- Desai, Ostrowski, Kumar (2001): on the kinematic model, l' = alpha_1 (l_d - l) and
  psi' = alpha_2 (psi_d - psi), so both converge exponentially at those rates.

The closed loops are integrated here with a classical RK4 whose right-hand side evaluates the
law (the continuous-time systems the papers analyse), independently of ``agents/plant.py``.
Then each law runs in the car (the runtime, the reconstruction, the estimator of
``agents/laws/base.py``) on the paper scenario, and through an outage (the runtime's rest and
catch-up serve it as they serve the GPI law).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm

from agents.config import (
    ActuatorLimits,
    CarConfig,
    ControllerDesign,
    DesaiOptions,
    FollowerOptions,
    InitialState,
    ReferenceConfig,
    SimConfig,
    TimingConfig,
)
from agents.control_output import MODE_REST, MODE_TRACK
from agents.flatness import u_from_flat
from agents.harness import SimResult, default_paper_config, simulate
from agents.laws.desai import desai_law, separation_bearing
from agents.laws.dfl_pd import dfl_pd_law
from agents.laws.kanayama import error_posture, kanayama_law, lyapunov
from agents.references import PaperBlend, make_reference
from bus.impairment import ImpairmentConfig, LinkImpairment

REF = make_reference(ReferenceConfig(kind="paper_blend"))
assert isinstance(REF, PaperBlend)


def ref_posture(t: float) -> tuple[float, float, float, float, float]:
    """(x_r, y_r, th_r, v_r, w_r) of the paper's reference: a unicycle can drive it exactly."""
    q = REF.evaluate(t)
    (x, y), (dx, dy), (ddx, ddy) = q.p.tolist(), q.dp.tolist(), q.ddp.tolist()
    v = math.hypot(dx, dy)
    return x, y, math.atan2(dy, dx), v, (dx * ddy - dy * ddx) / (v * v)


def rk4(f: Callable[[float, np.ndarray], np.ndarray], x0: np.ndarray, t0: float, t1: float,
        h: float) -> tuple[np.ndarray, np.ndarray]:
    n = int(round((t1 - t0) / h))
    ts = t0 + h * np.arange(n + 1)
    xs = np.empty((n + 1, x0.size))
    xs[0] = x = np.array(x0, dtype=float)
    for i in range(n):
        t = ts[i]
        k1 = f(t, x)
        k2 = f(t + h / 2, x + h / 2 * k1)
        k3 = f(t + h / 2, x + h / 2 * k2)
        k4 = f(t + h, x + h * k3)
        xs[i + 1] = x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ts, xs


# ------------------------------------------------------------------ Kanayama: Lyapunov
KX, KY, KTH = 2.0, 4.0, 4.0


@pytest.mark.parametrize("offset", [(0.8, -0.5, 0.6), (-1.2, 0.4, -2.5), (0.05, 1.5, 2.9)])
def test_kanayama_lyapunov_function_decreases_as_the_paper_states(offset) -> None:
    dx0, dy0, dth0 = offset
    t0 = 3.0
    xr, yr, thr, _, _ = ref_posture(t0)

    def closed_loop(t: float, q: np.ndarray) -> np.ndarray:
        xr, yr, thr, vr, wr = ref_posture(t)
        xe, ye, the = error_posture(q[0], q[1], q[2], xr, yr, thr)
        v, w = kanayama_law(xe, ye, the, vr, wr, KX, KY, KTH)
        return np.array([v * math.cos(q[2]), v * math.sin(q[2]), w])

    ts, qs = rk4(closed_loop, np.array([xr + dx0, yr + dy0, thr + dth0]), t0, t0 + 12.0, 1e-3)
    V, Vdot_paper = [], []
    for t, q in zip(ts, qs, strict=True):
        xr, yr, thr, vr, _ = ref_posture(t)
        xe, ye, the = error_posture(q[0], q[1], q[2], xr, yr, thr)
        V.append(lyapunov(xe, ye, the, KY))
        Vdot_paper.append(-KX * xe * xe - vr * KTH * math.sin(the) ** 2 / KY)
    V, Vdot_paper = np.array(V), np.array(Vdot_paper)
    assert np.all(np.diff(V) <= 1e-12 * V[0]), "V increased along the closed loop"
    # V' along the trajectory (fourth-order central differences) is the paper's expression.
    h = ts[1] - ts[0]
    Vdot = (-V[4:] + 8 * V[3:-1] - 8 * V[1:-3] + V[:-4]) / (12 * h)
    scale = np.max(np.abs(Vdot_paper))
    assert np.max(np.abs(Vdot - Vdot_paper[2:-2])) < 1e-6 * scale
    assert V[-1] < 1e-6 * V[0]  # and it goes to zero (v_r > 0 on this reference)


def test_the_lyapunov_check_sees_a_law_without_the_lateral_term() -> None:
    # The check above is not vacuous: drop the lateral term v_r K_y y_e from w (what the
    # paper's proof needs to cancel the cross term v_r y_e sin(th_e) of V'), and V rises.
    t0 = 3.0
    xr, yr, thr, _, _ = ref_posture(t0)

    def closed_loop(t: float, q: np.ndarray) -> np.ndarray:
        xr, yr, thr, vr, wr = ref_posture(t)
        xe, ye, the = error_posture(q[0], q[1], q[2], xr, yr, thr)
        v, _ = kanayama_law(xe, ye, the, vr, wr, KX, KY, KTH)
        w = wr + vr * KTH * math.sin(the)
        return np.array([v * math.cos(q[2]), v * math.sin(q[2]), w])

    ts, qs = rk4(closed_loop, np.array([xr + 0.8, yr - 0.5, thr + 0.6]), t0, t0 + 12.0, 1e-3)
    V = np.array([lyapunov(*error_posture(q[0], q[1], q[2], *ref_posture(t)[:3]), KY)
                  for t, q in zip(ts, qs, strict=True)])
    assert np.max(np.diff(V)) > 1e-6


# ------------------------------------------------------------------ DFL + PD: linear error
def test_dfl_pd_error_obeys_the_linear_second_order_dynamics() -> None:
    wn, zeta = 2.0, 0.7
    kp, kd = wn * wn, 2 * zeta * wn
    t0 = 2.0

    def closed_loop(t: float, q: np.ndarray) -> np.ndarray:
        x, y, th, v = q
        r = REF.evaluate(t)
        vx, vy = v * math.cos(th), v * math.sin(th)
        ax, ay = dfl_pd_law(x, y, vx, vy, *r.p.tolist(), *r.dp.tolist(), *r.ddp.tolist(), kp, kd)
        a, w = u_from_flat(vx, vy, v, ax, ay)
        return np.array([vx, vy, w, a])

    r0 = REF.evaluate(t0)
    th0 = math.atan2(r0.dp[1], r0.dp[0]) + 0.4
    q0 = np.array([r0.p[0] + 0.3, r0.p[1] - 0.2, th0, 1.1 * float(np.hypot(*r0.dp))])
    ts, qs = rk4(closed_loop, q0, t0, t0 + 8.0, 1e-3)
    assert qs[:, 3].min() > 0.2  # v != 0: the linearisation holds throughout
    e0 = q0[:2] - r0.p
    de0 = q0[3] * np.array([math.cos(q0[2]), math.sin(q0[2])]) - r0.dp
    A = np.array([[0.0, 1.0], [-kp, -kd]])
    worst = 0.0
    for t, q in zip(ts, qs, strict=True):
        e = q[:2] - REF.evaluate(t).p
        phi = expm(A * (t - t0))
        predicted = np.array([phi[0] @ [e0[i], de0[i]] for i in range(2)])
        worst = max(worst, float(np.max(np.abs(e - predicted))))
    print(f"\nDFL + PD: largest deviation from e'' + kd e' + kp e = 0: {worst:.2e} m")
    assert worst < 1e-8 * float(np.hypot(*e0))


# ------------------------------------------------------------------ Desai: l and psi
@pytest.mark.parametrize("start", [(0.6, 0.9, 0.3), (-0.4, -0.7, -0.5)])
def test_desai_separation_and_bearing_converge_exponentially(start) -> None:
    d, a1, a2, l_d, psi_d = 0.3, 1.5, 2.5, 0.8, 2.6  # a follower behind and to one side
    t0 = 1.0

    def closed_loop(t: float, q: np.ndarray) -> np.ndarray:
        xi, yi, thi, vi, wi = ref_posture(t)
        l, psi, gamma = separation_bearing(q[0], q[1], q[2], xi, yi, thi, d)
        v, w, _ = desai_law(l, psi, gamma, vi, wi, l_d, psi_d, a1, a2, d)
        return np.array([v * math.cos(q[2]), v * math.sin(q[2]), w])

    xi, yi, thi, _, _ = ref_posture(t0)
    dx, dy, dth = start
    place = psi_d + thi  # start near the set-point's side, heading near the leader's
    q0 = np.array([xi + 0.8 * math.cos(place) + dx, yi + 0.8 * math.sin(place) + dy,
                   thi + dth])
    ts, qs = rk4(closed_loop, q0, t0, t0 + 6.0, 1e-3)
    ls, psis = [], []
    for t, q in zip(ts, qs, strict=True):
        xi, yi, thi, _, _ = ref_posture(t)
        l, psi, _ = separation_bearing(q[0], q[1], q[2], xi, yi, thi, d)
        ls.append(l)
        psis.append(psi)
    ls, psis = np.array(ls), np.array(psis)
    tau = ts - t0
    l_pred = l_d + (ls[0] - l_d) * np.exp(-a1 * tau)
    psi_err0 = math.remainder(psis[0] - psi_d, 2 * math.pi)
    psi_pred = psi_err0 * np.exp(-a2 * tau)
    psi_err = np.array([math.remainder(p - psi_d, 2 * math.pi) for p in psis])
    assert abs(ls[0] - l_d) > 0.05 and abs(psi_err0) > 0.05  # there is something to converge
    np.testing.assert_allclose(ls, l_pred, atol=1e-9)
    np.testing.assert_allclose(psi_err, psi_pred, atol=1e-9)


# ------------------------------------------------------------------ in the car
def local_error(res: SimResult, car: str = "f1", pred: str = "leader", T: float = 0.5
                ) -> tuple[np.ndarray, np.ndarray]:
    F, L = res.telemetry[car], res.telemetry[pred]
    t = F["t_s"]
    m = t >= T - 1e-12
    px = np.interp(t[m] - T, L["t_s"], L["x_m"])
    py = np.interp(t[m] - T, L["t_s"], L["y_m"])
    return t[m], np.hypot(F["x_m"][m] - px, F["y_m"][m] - py)


@pytest.fixture(scope="module", params=["kanayama", "dfl_pd", "desai"])
def paper_run(request: pytest.FixtureRequest) -> tuple[str, SimResult]:
    base = default_paper_config(duration_s=30.0)
    leader, follower = base.cars
    law = ControllerDesign(law=request.param)
    return request.param, simulate(replace(base, cars=(leader, replace(follower,
                                                                        controller=law))))


def test_each_baseline_converges_on_the_paper_scenario(paper_run) -> None:
    law, res = paper_run
    t, e = local_error(res)
    F = res.telemetry["f1"]
    steady = float(np.sqrt(np.mean(e[t >= 20.0] ** 2)))
    peak = float(e[t >= 2.5].max())
    print(f"\n{law}: local error after the clutch max {peak:.3e} m, last 10 s rms {steady:.3e} m")
    assert np.all(F["mode"] == MODE_TRACK)
    assert steady < 2e-4 and peak < 0.05  # measured 2.4e-5 .. 8.9e-5 m, 5.5e-3 .. 2.1e-2 m
    assert res.guards["f1"]["reversal"] == 0 and F["v_mps"].min() > 0.0
    cols = {"kanayama": ("xe_m", "ye_m", "thetae_rad", "lyapunov_m2"), "dfl_pd": (),
            "desai": ("l_m", "psi_rad")}[law]
    assert all(c in F for c in cols) and "bx_mps2" not in F
    tf = F["t_s"]
    if law == "kanayama":  # the law's own V shrinks from the start to the circle
        V = F["lyapunov_m2"]
        assert V[tf <= 1.0].max() > 1e3 * V[tf >= 20.0].max()
    if law == "desai":  # the default set-point: l = d, psi = 0
        last = tf >= 20.0
        assert np.max(np.abs(F["l_m"][last] - DesaiOptions().d_m)) < 1e-3
        assert np.max(np.abs(F["psi_rad"][last])) < 1e-2


@pytest.mark.parametrize("law", ["kanayama", "dfl_pd"])
def test_a_baseline_leader_tracks_its_reference(law: str) -> None:
    base = default_paper_config(duration_s=20.0)
    leader, follower = base.cars
    res = simulate(replace(base, cars=(replace(leader, controller=ControllerDesign(law=law)),
                                       follower)))
    L = res.telemetry["leader"]
    t = L["t_s"]
    e = np.hypot(L["x_m"] - L["ref_x_m"], L["y_m"] - L["ref_y_m"])
    print(f"\n{law} leader: |p - p*| max after 2.5 s {e[t >= 2.5].max():.3e} m, "
          f"last 5 s {e[t >= 15.0].max():.3e} m")
    assert e[0] > 0.1 and e[t >= 15.0].max() < 1e-3


def test_the_runtime_rests_and_resumes_a_baseline_through_an_outage() -> None:
    # As tests/test_noise_jitter.py's outage, with Kanayama's law: the runtime's safe stop,
    # rest and catch-up act for it exactly as for the GPI law.
    outage = (3.0, 7.0)
    leader = CarConfig(car_id="leader", role="leader",
                       initial=InitialState(4.0, 0.0, math.pi / 2, 0.4))
    follower = CarConfig(car_id="f1", role="follower", follows="leader", delay_s=0.5,
                         initial=InitialState(4.0, -0.2, math.pi / 2, 0.4),
                         follower=FollowerOptions(m_from="unclutched"),
                         limits=ActuatorLimits(v_min_mps=0.0),
                         controller=ControllerDesign(law="kanayama"))
    cfg = SimConfig(cars=(leader, follower),
                    reference=ReferenceConfig(kind="circle", params=(("omega_radps", 0.1),)),
                    timing=TimingConfig(duration_s=20.0))
    res = simulate(cfg, {("leader", "f1"): LinkImpairment(ImpairmentConfig(outages=(outage,)),
                                                          seed=1)})
    F = res.telemetry["f1"]
    t, mode = F["t_s"], F["mode"]
    g = res.guards["f1"]
    assert g["rest_entries"] == 1 and g["resumes"] == 1
    rest = mode == MODE_REST
    assert abs(t[rest].max() - (outage[1] + 0.5)) < 2e-3  # resumed when t - T reaches 7 s
    assert np.all(np.diff(F["v_mps"][rest]) <= 1e-12)  # never speeds up in rest
    assert F["v_mps"][rest][-1] < 0.02  # nearly at rest when the reference returns
    catchup = F["catchup"] == 1
    assert t[catchup].min() == pytest.approx(t[rest].max() + 1e-3, abs=1e-9)
    te, e = local_error(res)
    print(f"\nKanayama through a 4 s outage: error at rest {e[(te > 6) & (te < 7)].max():.3f} m,"
          f" last second {e[te >= 19.0].max():.2e} m")
    # Kanayama's gains scale with v_r: at 0.4 m/s the lateral error decays at about
    # v_r sqrt(K_y) = 0.8 /s (measured: 6e-3 m at 15 s, 4e-4 m at 19 s)
    assert e[(te > 6) & (te < 7)].max() > 0.5 and e[te >= 19.0].max() < 1e-3
