"""String-stability analysis (``agents.string_stability``) against an independent construction
and against the harness.

Independent construction (no ``agents.linear_model``, no ``agents.observer``, no
``agents.string_stability`` in it): the one-axis loop written by hand from equations.md,
discretised with scipy's ZOH, and the reconstruction's response measured by feeding the real
``ReferenceHistory`` the samples of a complex exponential (x = cos, y = sin) and evaluating it
where the car does (the position at t - T, the feed-forward acceleration at t - T + dt/2),
averaged over the ten phases of t - T on the 100 Hz publish grid:

    plant     x'' = a,  a = a_fb + f (f: feed-forward, 0 without the option)
    observer  (s + 20)^5 GPI on e = x - r with b = a_fb
    law       a_fb = -z1 - k1 e2_hat - k0 e

Harness: a chain of followers on a straight line, every car started on its reference, the leader's
reference perturbed by a small lateral sinusoid at the analysis' peak frequency. In steady state
the ratio of a car's local-error amplitude to its predecessor's is |H(w)| (identical loops), which
the analysis predicts.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np
import pytest
import scipy.signal as sig

import agents.harness as harness_mod
from agents.config import (
    CarConfig,
    FollowerOptions,
    InitialState,
    ReconstructionOptions,
    ReferenceConfig,
    SimConfig,
    TimingConfig,
)
from agents.delayed_reference import PositionSample, ReferenceHistory
from agents.references import RefPoint
from agents.string_stability import FollowerLoop, analyze, peak, predicted_ratios
from tests.helpers.linear import observer_matrices

K0 = K1 = 4.0
L5 = (100.0, 4000.0, 8e4, 8e5, 3.2e6)  # (s + 20)^5
DT = 1e-3
PUB = 100.0


def _history_response(w: float, opts: ReconstructionOptions) -> tuple[complex, complex]:
    """D0, D2 of the real ReferenceHistory for exp(j w t), averaged over the query phases."""
    hist = ReferenceHistory(opts)
    for j in range(-100, 101):
        t = j / PUB
        hist.insert(PositionSample(j + 100, t, t, math.cos(w * t), math.sin(w * t)))
    d0 = d2 = 0j
    for i in range(10):
        tq = i * DT
        ref = hist.evaluate(tq)
        ax, ay = hist.acceleration_at(tq + 0.5 * DT)
        rot = np.exp(-1j * w * tq)
        d0 += complex(ref.p[0], ref.p[1]) * rot
        d2 += complex(ax, ay) * rot
    return d0 / 10, d2 / 10


def _zoh(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n, m = B.shape
    Ad, Bd, *_ = sig.cont2discrete((A, B, np.eye(n), np.zeros((n, m))), DT, method="zoh")
    return Ad, Bd


@functools.cache
def _loop_matrices() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, Br, Bf): X+ = A X + Br r + Bf f of the hand-written loop, X = (x, x', xi)."""
    n_o = len(L5)
    Ao, Bb, By = observer_matrices(L5)  # the hand-written observer of the independent linear check
    Adp, Bdp = _zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]))
    Ado, Bdo = _zoh(Ao, np.column_stack([Bb, By]))
    n = 2 + n_o
    K = np.zeros(n)  # a_fb = K X + K0 r
    K[0] = -K0
    K[3] = -K1  # e2_hat
    K[4] = -1.0  # z1
    A = np.zeros((n, n))
    Br = np.zeros(n)
    Bf = np.zeros(n)
    A[:2, :2] = Adp
    A[:2] += np.outer(Bdp[:, 0], K)
    Br[:2] += Bdp[:, 0] * K0
    Bf[:2] += Bdp[:, 0]
    A[2:, 2:] = Ado
    A[2:] += np.outer(Bdo[:, 0], K)
    Br[2:] += Bdo[:, 0] * K0
    A[2:, 0] += Bdo[:, 1]
    Br[2:] -= Bdo[:, 1]
    return A, Br, Bf


def independent_H(w: float, feedforward: bool, opts: ReconstructionOptions) -> complex:
    A, Br, Bf = _loop_matrices()
    n = A.shape[0]
    d0, d2 = _history_response(w, opts)
    B = Br * d0 + (Bf * d2 if feedforward else 0.0)
    z = np.exp(1j * w * DT)
    return complex(np.linalg.solve(z * np.eye(n) - A, B)[0])


def _follower(feedforward: str, hw: float = 0.05) -> CarConfig:
    return CarConfig(car_id="F1", role="follower", follows="L",
                     follower=FollowerOptions(feedforward=feedforward),  # type: ignore[arg-type]
                     reconstruction=ReconstructionOptions(half_window_s=hw))


@pytest.mark.parametrize("ff", ["none", "reference_acceleration"])
@pytest.mark.parametrize("hw", [0.05, 0.03])
def test_transfer_equals_the_independent_construction(ff: str, hw: float) -> None:
    car = _follower(ff, hw)
    loop = FollowerLoop.of(car, 1.0 / DT, PUB)
    ws = np.array([0.5, 3.0, 14.8, 16.5, 60.0, 400.0])
    mod = loop.transfer(ws)
    ind = np.array([independent_H(w, ff != "none", car.reconstruction) for w in ws])
    rel = np.abs(mod / ind - 1.0)
    print(f"\n{ff} hw {hw}: |H| {np.round(np.abs(ind), 6)}, max rel diff {rel.max():.1e}")
    assert rel.max() < 1e-6


def test_peak_found_on_the_independent_curve() -> None:
    """The sweep's sup and its frequency agree with a dense scan of the independent H."""
    for ff in ("none", "reference_acceleration"):
        car = _follower(ff)
        sup, w_pk = peak(FollowerLoop.of(car, 1.0 / DT, PUB))
        ws = np.linspace(0.7 * w_pk, 1.3 * w_pk, 61)
        mags = np.array([abs(independent_H(w, ff != "none", car.reconstruction)) for w in ws])
        print(f"\n{ff}: analysis sup {sup:.6f} at {w_pk:.3f}; scan {mags.max():.6f} at "
              f"{ws[mags.argmax()]:.3f}")
        assert mags.max() <= sup * (1 + 1e-6)
        assert mags.max() >= sup * (1 - 1e-4)
        assert abs(ws[mags.argmax()] - w_pk) <= 0.6 * w_pk / 60  # one scan step


def test_paper_law_is_not_string_stable_and_feedforward_nearly_is() -> None:
    lead = CarConfig(car_id="L", role="leader", initial=InitialState(0.0, 0.0, 0.0, 1.0))
    for ff, lo, hi in (("none", 1.5, 4.0), ("reference_acceleration", 1.0, 1.1)):
        cars = [lead]
        for k in range(1, 4):
            cars.append(replace(_follower(ff), car_id=f"F{k}", follows=cars[-1].car_id))
        res = analyze(SimConfig(cars=tuple(cars)))
        f = res.followers
        assert [x.car_id for x in f] == ["F1", "F2", "F3"]
        assert lo < f[0].sup_gain < hi
        assert f[2].amplification == pytest.approx(f[0].sup_gain ** 3, rel=1e-9)
        assert not res.string_stable


# ----------------------------------------------------------------------------- the harness
EPS_M = 1e-3  # lateral perturbation of the leader's reference, m
SPEED = 1.0


class _Wobble:
    """A straight line along +x at SPEED plus EPS_M sin(w t) (1 - exp(-t)) in y (t > 0)."""

    def __init__(self, w: float) -> None:
        self.w = w

    def evaluate(self, t_s: float) -> RefPoint:
        w = self.w
        g = g1 = g2 = 0.0
        if t_s > 0.0:
            e = math.exp(-t_s)
            s, c = math.sin(w * t_s), math.cos(w * t_s)
            g = s * (1 - e)
            g1 = w * c * (1 - e) + s * e
            g2 = -w * w * s * (1 - e) + 2 * w * c * e - s * e
        return RefPoint(np.array([SPEED * t_s, EPS_M * g]), np.array([SPEED, EPS_M * g1]),
                        np.array([0.0, EPS_M * g2]))


def _measured_ratios(ff: str, w: float, n: int, monkeypatch: pytest.MonkeyPatch) -> list[float]:
    T = 0.5
    lead = CarConfig(car_id="L", role="leader", initial=InitialState(0.0, 0.0, 0.0, SPEED))
    cars = [lead]
    for k in range(1, n + 1):
        cars.append(replace(_follower(ff), car_id=f"F{k}", follows=cars[-1].car_id, delay_s=T,
                            initial=InitialState(-k * T * SPEED, 0.0, 0.0, SPEED)))
    cfg = SimConfig(cars=tuple(cars), reference=ReferenceConfig(kind="line"),
                    timing=TimingConfig(duration_s=14.0))
    monkeypatch.setattr(harness_mod, "make_reference", lambda _cfg: _Wobble(w))
    res = harness_mod.simulate(cfg)
    amp = []
    for k in range(1, n + 1):
        F, P = res.telemetry[f"F{k}"], res.telemetry[cars[k - 1].car_id]
        t = F["t_s"]
        m = t >= 9.0
        ex = F["x_m"][m] - np.interp(t[m] - T, P["t_s"], P["x_m"])
        ey = F["y_m"][m] - np.interp(t[m] - T, P["t_s"], P["y_m"])
        amp.append(float(np.max(np.hypot(ex, ey))))
    return [amp[i] / amp[i - 1] for i in range(1, n)]


@pytest.mark.parametrize("ff", ["none", "reference_acceleration"])
def test_analysis_agrees_with_the_harness(ff: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Measured ratio of peak local errors per car vs the predicted |H(w)| at the peak w."""
    car = _follower(ff)
    sup, w_pk = peak(FollowerLoop.of(car, 1.0 / DT, PUB))
    cfg = SimConfig(cars=(CarConfig(car_id="L", role="leader",
                                    initial=InitialState(0.0, 0.0, 0.0, 1.0)), car))
    pred = predicted_ratios(cfg, w_pk)["F1"]
    assert pred == pytest.approx(sup, rel=1e-12)
    meas = _measured_ratios(ff, w_pk, 4, monkeypatch)
    print(f"\n{ff}: w = {w_pk:.3f} rad/s, predicted |H| {pred:.4f}, measured ratios "
          f"{[round(r, 4) for r in meas]}")
    for r in meas:
        assert r == pytest.approx(pred, rel=0.005)  # measured within 0.2 %


def test_formation_analyze_cli(tmp_path, capsys) -> None:
    import json
    from pathlib import Path

    from formation.cli.app import main

    root = Path(__file__).resolve().parents[1]
    png, js = tmp_path / "h.png", tmp_path / "h.json"
    rc = main(["analyze", str(root / "scenarios" / "chain5.toml"), "--plot", str(png),
               "--json", str(js)])
    out = capsys.readouterr().out
    assert rc == 0
    assert png.stat().st_size > 10_000
    data = json.loads(js.read_text())
    assert [f["car"] for f in data["followers"]] == ["F1", "F2", "F3", "F4", "F5"]
    assert not data["string_stable"]
    assert "NOT string stable" in out and "F5" in out
    f5 = data["followers"][-1]
    assert f5["amplification"] == pytest.approx(data["followers"][0]["sup_gain"] ** 5, rel=1e-6)
    assert main(["analyze", str(tmp_path / "missing.toml")]) == 2
