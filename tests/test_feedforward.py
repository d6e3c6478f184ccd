"""The follower's optional reference-acceleration feed-forward (``feedforward =
"reference_acceleration"``) and the chain configuration that uses it (scenarios/chain20.toml)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from agents.config import CarConfig, FollowerOptions, ReconstructionOptions
from agents.delayed_reference import PositionSample, ReferenceHistory
from agents.follower import FollowerController
from formation.analysis.metrics_file import load_metrics
from formation.analysis.metrics_model import Metrics
from formation.launch.inprocess import run_inprocess
from formation.scenario.chain import chain_text
from formation.scenario.document import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def test_acceleration_of_the_fit_is_exact_on_a_cubic() -> None:
    hist = ReferenceHistory(ReconstructionOptions())
    def p(t: float) -> tuple[float, float]:
        return 1.0 + 0.5 * t - 0.3 * t**2 + 0.2 * t**3, -2.0 + 0.1 * t**2 - 0.05 * t**3
    for j in range(200):
        t = j / 100.0
        hist.insert(PositionSample(j, t, t, *p(t)))
    for tq in (0.5, 0.733, 1.2345):
        hist.evaluate(tq)
        ax, ay = hist.acceleration_at(tq + 0.0005)
        t = tq + 0.0005
        assert ax == pytest.approx(-0.6 + 1.2 * t, abs=1e-8)
        assert ay == pytest.approx(0.2 - 0.3 * t, abs=1e-8)


@pytest.mark.parametrize("ff", ["none", "reference_acceleration"])
def test_on_the_reference_the_command_is_the_feedforward(ff: str) -> None:
    """Car exactly on its reference with the observer at zero error: the law's part is 0, so the
    commanded flat acceleration is the feed-forward (or 0 for the paper's law)."""
    cfg = CarConfig("F1", "follower", follows="L", follower=FollowerOptions(feedforward=ff))
    hist = ReferenceHistory(cfg.reconstruction)
    R, W = 4.0, 0.5
    for j in range(-100, 1):
        t = j / 100.0
        hist.insert(PositionSample(j + 100, t, t, R * math.cos(W * t), R * math.sin(W * t)))
    ctl = FollowerController(cfg)
    ref = hist.evaluate(-0.5)
    y = ref.p.copy()
    ctl.start(0.0, y, ref)
    acc = hist.acceleration_at(-0.5 + 0.0005)
    out = ctl.step(0.0, 1e-3, y, ref, acc)
    v = ref.dp
    f = np.array(acc) if ff != "none" else np.zeros(2)
    s = float(np.hypot(*v))
    assert out.u[0] == pytest.approx(float(v @ f) / s, abs=1e-12)
    assert out.u[1] == pytest.approx(float(v[0] * f[1] - v[1] * f[0]) / s**2, abs=1e-12)
    if ff != "none":  # the centripetal acceleration of the circle, 1 m/s^2
        assert float(np.hypot(*acc)) == pytest.approx(R * W * W, rel=1e-4)


def test_the_paper_pair_keeps_the_papers_law() -> None:
    for c in load_scenario(ROOT / "scenarios" / "paper.toml").to_sim_config().cars:
        assert c.follower.feedforward == "none" and c.observer.disturbance_order == 3
    cars = load_scenario(ROOT / "scenarios" / "chain20.toml").to_sim_config().cars
    assert len(cars) == 21 and cars[0].observer.disturbance_order == 3
    assert all(c.follower.feedforward == "reference_acceleration" for c in cars[1:])
    assert [c.follows for c in cars[1:]] == ["L"] + [f"F{k}" for k in range(1, 20)]
    assert all(c.initial is not None for c in cars)  # offset rule resolved


def chain_from_chain20(n: int, duration_s: float, tmp_path: Path) -> Metrics:
    base = ROOT / "scenarios" / "chain20.toml"
    path = tmp_path / f"c{n}.toml"
    path.write_text(chain_text(tomllib.loads(base.read_text()), n, str(base)))
    run = run_inprocess(load_scenario(path), tmp_path / "run", duration_s=duration_s,
                        plots=False)
    return load_metrics(run)


def check_scaling(m: Metrics, n: int) -> None:
    cars = m.cars
    fol = [f"F{k}" for k in range(1, n + 1)]
    assert not any(cars[c].diverged for c in cars)
    peaks = [cars[c].max_error_m for c in fol]
    assert max(peaks) < 1.0  # every follower's max error after the clutch
    assert all(cars[c].rms_error_last10s_m <= 1e-4 for c in fol)
    assert peaks[-1] <= 1.5 * max(peaks[:5])


@pytest.mark.slow
def test_chain_of_6_from_chain20_converges_without_growth(tmp_path: Path) -> None:
    m = chain_from_chain20(6, 17.0, tmp_path)
    check_scaling(m, 6)
    ratios = [m.cars[f"F{k}"].peak_error_ratio for k in range(2, 7)]
    assert max(ratios) < 1.1


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_chain_of_50_from_chain20(tmp_path: Path) -> None:
    import time

    from formation.analysis.chain_metrics import summary_lines

    t0 = time.monotonic()
    m = chain_from_chain20(50, 40.0, tmp_path)
    print(f"\nchain of 50, 40 s, one process: wall {time.monotonic() - t0:.1f} s")
    print("\n".join(summary_lines(m)))
    check_scaling(m, 50)
