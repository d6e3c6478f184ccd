"""A chain of five followers (car k follows car k - 1 with T = 0.5 s) in the harness.

Circle reference (radius 4 m, 0.5 rad/s; the leader starts on it), 1 kHz, 100 Hz samples,
16 s (shortened from the paper's 40 s to keep this file fast: the circle needs no blend and the
local errors are steady to ~1e-3 of their value by 14 s).

- On their references (every follower on the straight pre-roll line of the leader, at
  p_L(-kT), with the leader's heading and speed), the paper's default options: steady local
  errors are equal along the chain (the sampled-data prediction) and the global error grows
  linearly with k.
- Off their references by the offset rule: with the paper's default ``m_from = "v_hat"`` some
  followers reverse and the last one diverges (measured while writing this test: f5 reached
  1e109 m). The documented robust option ``m_from = "unclutched"`` (M built from the observer's
  own-velocity estimate e2_hat + p'_{k-1}(t - T)) keeps every car moving forward and converging,
  with no speed floor or actuator limit needed.

Bounds, none taken from this code's output: the steady local errors against the sampled-data
prediction (``agents.linear_model``); the growth of the errors along the chain against the
string-stability analysis (``agents.string_stability``): e_{k+1}(w) = H(w) e_k(w), so by
Parseval ||e_{k+1}||_2 <= sup_w |H(w)| ||e_k||_2 for loops that start at rest.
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
from agents.linear_model import loop_gains, predicted_circle_error
from agents.plant import preroll_state
from agents.string_stability import analyze

R, W, T, N, DUR = 4.0, 0.5, 0.5, 5, 16.0
LEADER0 = InitialState(R, 0.0, math.pi / 2, R * W)
ROBUST = FollowerOptions(m_from="unclutched")


def chain_config(on_reference: bool, options: FollowerOptions) -> SimConfig:
    cars = [CarConfig(car_id="leader", role="leader", initial=LEADER0)]
    for k in range(1, N + 1):
        init = None
        if on_reference:
            s = preroll_state(LEADER0, -T * k)
            init = InitialState(*(float(q) for q in s))
        cars.append(CarConfig(car_id=f"f{k}", role="follower", follows=cars[-1].car_id,
                              delay_s=T, follower=options, initial=init))
    return SimConfig(cars=tuple(cars), reference=ReferenceConfig(kind="circle"),
                     timing=TimingConfig(duration_s=DUR))


def errors(res: SimResult, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t_local, local, t_global, global) for follower k from the true positions."""
    tel = res.telemetry
    F, P, L = tel[f"f{k}"], tel["leader" if k == 1 else f"f{k - 1}"], tel["leader"]
    t = F["t_s"]

    def err(src: dict, delay: float) -> tuple[np.ndarray, np.ndarray]:
        m = t >= delay - 1e-12
        px = np.interp(t[m] - delay, src["t_s"], src["x_m"])
        py = np.interp(t[m] - delay, src["t_s"], src["y_m"])
        return t[m], np.hypot(F["x_m"][m] - px, F["y_m"][m] - py)

    tl, el = err(P, T)
    tg, eg = err(L, k * T)
    return tl, el, tg, eg


def report(res: SimResult, label: str) -> dict[str, np.ndarray]:
    peaks, lasts, glob, l2 = [], [], [], []
    dt = 1.0 / res.config.timing.control_rate_hz
    for k in range(1, N + 1):
        tl, el, tg, eg = errors(res, k)
        peaks.append(el.max())
        lasts.append(el[tl >= DUR - 2.0].max())
        glob.append(eg[tg >= DUR - 2.0].max())
        l2.append(math.sqrt(float(np.sum(el ** 2)) * dt))  # ||e_k||_2 over the run, m s^0.5
    peaks_a = np.array(peaks)
    print(f"\n{label}:")
    for k in range(N):
        print(f"  f{k + 1}: peak local {peaks[k]:.4e} m, last-2-s local {lasts[k]:.4e} m, "
              f"global {glob[k]:.4e} m, min v {res.telemetry[f'f{k + 1}']['v_mps'].min():.3f}"
              f" m/s, guards {res.guards[f'f{k + 1}']}")
    print("  peak local ratios f(k+1)/f(k):", np.round(peaks_a[1:] / peaks_a[:-1], 4).tolist())
    l2_a = np.array(l2)
    print("  L2 local ratios f(k+1)/f(k):", np.round(l2_a[1:] / l2_a[:-1], 4).tolist())
    return {"peak": peaks_a, "last": np.array(lasts), "global": np.array(glob), "l2": l2_a}


def sup_gains(res: SimResult) -> np.ndarray:
    """sup_w |H(w)| of followers f2..fN (the string-stability analysis of the chain)."""
    by_id = {f.car_id: f.sup_gain for f in analyze(res.config).followers}
    return np.array([by_id[f"f{k}"] for k in range(2, N + 1)])


@pytest.fixture(scope="module")
def on_ref() -> SimResult:
    return simulate(chain_config(True, FollowerOptions()))


@pytest.fixture(scope="module")
def offset() -> SimResult:
    return simulate(chain_config(False, ROBUST))


def test_chain_on_references_steady_local_errors_equal_global_linear(on_ref):
    r = report(on_ref, "chain of 5 on their references, default options")
    pred = predicted_circle_error(R, W, T, loop_gains(on_ref.config.cars[1]), 1e-3)
    assert np.all(np.abs(r["last"] / pred - 1.0) < 5e-3)
    k = np.arange(1, N + 1)
    assert np.all(np.abs(r["global"] / (k * pred) - 1.0) < 1e-2)
    # Along the chain (the turn onto the circle under the clutch): every car starts on its
    # reference, at rest in its error coordinates, so no car may amplify its predecessor's error
    # by more than its loop's peak gain (in L2); the paper's law is not string stable
    # (sup |H| > 1, tests/test_string_stability.py), so this is all the design promises.
    assert np.all(r["l2"][1:] <= sup_gains(on_ref) * r["l2"][:-1])
    for k in range(1, N + 1):
        assert np.all(on_ref.telemetry[f"f{k}"]["v_mps"] > 0.0)


def test_chain_off_references_robust_options_no_car_diverges(offset):
    r = report(offset, "chain of 5 by the offset rule, m_from='unclutched'")
    pred = predicted_circle_error(R, W, T, loop_gains(offset.config.cars[1]), 1e-3)
    for k in range(1, N + 1):
        tel = offset.telemetry[f"f{k}"]
        assert np.all(np.isfinite(tel["x_m"])) and np.all(tel["v_mps"] > 0.0)  # never reverses
        assert offset.guards[f"f{k}"]["rest_entries"] == 0
    # Converged to the steady error (the prediction) in the last 2 s.
    assert np.all(np.abs(r["last"] / pred - 1.0) < 5e-3)
    # Along the chain: the same string-stability bound as on the references. The offset start
    # is outside the linear theory (cars start off their references), so here it is the design
    # bound the chain must keep to, not an exact law.
    assert np.all(r["l2"][1:] <= sup_gains(offset) * r["l2"][:-1])


def test_chain_is_deterministic_and_tables_complete(offset):
    assert list(offset.telemetry) == ["leader"] + [f"f{k}" for k in range(1, N + 1)]
    assert set(offset.links) == {("leader", "f1")} | {(f"f{k}", f"f{k + 1}") for k in range(1, N)}
    for key, link in offset.links.items():
        assert np.all(link["dropped"] == 0)
        assert offset.history_outcomes[key[1]]["accepted"] == len(link["seq"])
