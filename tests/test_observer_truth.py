"""The GPI observers against the truth (agents/laws/gpi_truth.py, docs/equations.md).

In one process the car's true state is known, so what each GPI observer estimates is too: the
columns ``e1x_true .. z1y_true`` beside ``e1x_hat .. z1y``. Checked here: the truth is what
equations.md says the observer estimates (e = y - r, e' and the lumped z1 = e'' - b, the mean
over the hold); the estimation error is large while the clutch keeps the estimates out of the
law and falls by orders of magnitude once it is engaged; after that, what is left of the z1
error is what the GPI argument predicts for an internal model of degree p - 1 = 2 (the first
derivative it lacks, z1''', through the observer's (s + 20)^5: 10 z1''' / 20^3); metrics.json
reports its RMS per car. The virtual clock's equality with one process (tests/
test_virtual_clock.py) covers the truth columns too.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agents.car import TELEMETRY_COLUMNS, telemetry_columns
from agents.config import ActuatorLimits, ControllerDesign
from agents.control_output import MODE_TRACK
from agents.harness import SimResult, default_paper_config, simulate
from agents.laws.gpi_truth import TRUTH_COLUMNS
from formation.analysis.metrics import window_stats
from formation.cli.app import main
from formation.rundir.directory import read_json, read_table
from tests.helpers.e2e import SCENARIOS

EPS, T = 2.5, 0.5
LAMBDA = 20.0  # the observer's poles, (s + 20)^5


@pytest.fixture(scope="module")
def paper() -> SimResult:
    return simulate(default_paper_config(duration_s=15.0))


def _err(F: dict[str, np.ndarray], est: tuple[str, str], true: tuple[str, str]) -> np.ndarray:
    return np.hypot(F[est[0]] - F[true[0]], F[est[1]] - F[true[1]])


def _errors(F: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {"e1": _err(F, ("e1x_hat", "e1y_hat"), ("e1x_true", "e1y_true")),
            "e2": _err(F, ("e2x_hat", "e2y_hat"), ("e2x_true", "e2y_true")),
            "z1": _err(F, ("z1x", "z1y"), ("z1x_true", "z1y_true"))}


def test_the_truth_is_what_the_observer_estimates(paper: SimResult) -> None:
    for cid in ("leader", "f1"):
        F = paper.telemetry[cid]
        assert set(TRUTH_COLUMNS) <= set(F)
        track = F["mode"] == MODE_TRACK
        assert track.all()
        vx, vy = F["v_mps"] * np.cos(F["theta_rad"]), F["v_mps"] * np.sin(F["theta_rad"])
        # e = p - r, e' = v - r' (the observers run on the tracking error)
        np.testing.assert_array_equal(F["e1x_true"], F["x_m"] - F["ref_x_m"])
        np.testing.assert_array_equal(F["e1y_true"], F["y_m"] - F["ref_y_m"])
        np.testing.assert_allclose(F["e2x_true"], vx - F["ref_dx_mps"], atol=1e-12)
        np.testing.assert_allclose(F["e2y_true"], vy - F["ref_dy_mps"], atol=1e-12)
        # z1 = e'' - b, its mean over the hold: the change of e2_true over the tick, less b
        dt = np.diff(F["t_s"])
        for ax in "xy":
            de2 = np.diff(F[f"e2{ax}_true"]) / dt
            mean = F[f"z1{ax}_true"][:-1] + F[f"b{ax}_mps2"][:-1]
            if cid == "leader":  # p*'' is analytic: exactly its change over the tick
                np.testing.assert_allclose(mean, de2, atol=1e-7)
            else:  # the fit's p'' at t - T + dt/2: exact until a new sample changes the fit
                gap = np.abs(mean - de2)[F["t_s"][:-1] >= 1.0]
                # the window around t - T gains and loses a 100 Hz sample at its two ends:
                # about two ticks in ten (1 kHz) have a new fit
                refit = gap > 1e-9
                assert refit.mean() < 0.25 and gap.max() < 0.1
    # a law without a GPI observer records no truth; nor does a car on the real clock
    base = default_paper_config(duration_s=1.0)
    kan = replace(base.cars[1], controller=ControllerDesign(law="kanayama"))
    assert not set(TRUTH_COLUMNS) & set(telemetry_columns(kan, truth=True))
    assert telemetry_columns(base.cars[1], truth=False)[:len(TELEMETRY_COLUMNS)] == \
        TELEMETRY_COLUMNS
    assert not set(TRUTH_COLUMNS) & set(telemetry_columns(base.cars[1], truth=False))
    res = simulate(replace(base, cars=(base.cars[0], kan)))
    assert not set(TRUTH_COLUMNS) & set(res.telemetry["f1"])


def test_the_estimation_error_falls_once_the_clutch_is_engaged(paper: SimResult) -> None:
    for cid, late in (("leader", EPS + 1.0), ("f1", EPS + T + 1.0)):  # f1: after L's transient
        F = paper.telemetry[cid]
        t, errs = F["t_s"], _errors(F)
        for name in ("e2", "z1"):
            e = errs[name]
            start, during = e[t < 0.5].max(), e[(t >= 0.5) & (t < EPS)].max()
            after = e[(t >= late) & (t < 15.0)].max()
            print(f"\n{cid} {name}: max |error| {start:.2e} in the first 0.5 s, {during:.2e} "
                  f"until eps, {after:.2e} from {late:g} s")
            assert after < 1e-3 * start and after < 1e-2 * during


def test_the_remaining_z1_error_is_the_internal_models_residual(paper: SimResult) -> None:
    # The observer models z1 as a quadratic (z1' = z2, z2' = z3, z3' = 0). In a steady part,
    # its error equations with the poles (s + lam)^5 give for a slowly varying z1''':
    # l0 eps_e1 = z1''', eps_z1 = l3 eps_e1 = 10 lam^2 z1''' / lam^5 = 10 z1''' / lam^3.
    F = paper.telemetry["f1"]
    t = F["t_s"]
    err = _errors(F)["z1"]
    measured, predicted = [], []
    for a in np.arange(6.0, 14.0, 0.5):  # the ellipse (the blend starts at 15 s + T)
        w = (t >= a) & (t < a + 0.5)
        tau = t[w] - a - 0.25
        d3 = [6.0 * np.polyfit(tau, F[f"z1{ax}_true"][w], 4)[1] for ax in "xy"]  # z1''' there
        predicted.append(10.0 * float(np.hypot(*d3)) / LAMBDA**3)
        measured.append(float(np.sqrt(np.mean(err[w] ** 2))))
    m, p = float(np.sqrt(np.mean(np.square(measured)))), float(np.sqrt(np.mean(np.square(
        predicted))))
    print(f"\nf1 z1 error on the ellipse: rms {m:.2e} m/s^2, predicted 10 z1'''/lam^3 {p:.2e}")
    assert 0.5 * p < m < 2.0 * p  # measured 4.2e-5 against 5.9e-5


@pytest.mark.integration
def test_metrics_report_the_observer_error_per_car(tmp_path) -> None:
    out = tmp_path / "run"
    assert main(["run", str(SCENARIOS / "paper.toml"), "--inprocess", "--duration", "6",
                 "--out", str(out), "--quiet"]) == 0
    m = read_json(out / "metrics.json")
    for cid in ("L", "F1"):
        F = read_table(out / "cars" / f"{cid}.parquet")
        rms = m["cars"][cid]["observer"]["rms_error"]
        errs = _errors(F)
        for name, key in (("e1", "e1_m"), ("e2", "e2_mps"), ("z1", "z1_mps2")):
            assert rms[key] == pytest.approx(window_stats(F["t_s"], errs[name], EPS, 6.0)[0],
                                             rel=1e-12)
        assert rms["z1_mps2"] > rms["e2_mps"] > rms["e1_m"] > 0.0
    assert (out / "figures" / "observer.png").is_file()


def test_a_saturated_follower_observes_the_input_applied_and_converges() -> None:
    """F1 limited to |a| <= 1 m/s^2 saturates for most of its start. Its observer must take the
    acceleration the plant applied, not the one the law asked for: else z1 absorbs the
    difference, the law cancels it, and the follower winds up and diverges (it did: z1 grew
    to 1.6e5 m/s^2 and the error to metres)."""
    cfg = default_paper_config(duration_s=20.0)
    cars = list(cfg.cars)
    cars[1] = replace(cars[1], limits=ActuatorLimits(a_max_mps2=1.0))
    F = simulate(replace(cfg, cars=tuple(cars))).telemetry["f1"]
    t = F["t_s"]
    assert (F["guard_saturation"][t < 10] > 0).sum() > 500  # the limit acts, for long
    # against the truth (z1 = e'' - b with the b applied), as well as unsaturated (< 0.1)
    assert _errors(F)["z1"][t > 3].max() < 0.1
    e = np.hypot(F["x_m"] - F["ref_x_m"], F["y_m"] - F["ref_y_m"])
    assert np.sqrt(np.mean(e[t > 15] ** 2)) < 0.005  # converged: within 5 mm, not metres
