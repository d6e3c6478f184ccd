"""The ``robust`` profile (formation/scenario/profiles.py): one line in the scenario keeps the
paper pair bounded at 1 cm of Gaussian position noise per axis on every measurement, with no
reversal, where the paper's defaults reverse and diverge.

Each run is the whole paper scenario (40 s, the blend included), one process. The default suite
runs two seeds, the slow suite twenty; the figures per seed are the follower's local error
|p_F1(t) - p_L(t - T)| from the true positions: its RMS over [eps, end] and over the last 10 s,
its max over [eps, end], and the reversals: ticks where the car's true path went backwards
along its heading, and the car's own reversal guard count.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass

import numpy as np
import pytest

from agents.harness import simulate
from formation.scenario.document import parse_scenario
from tests.helpers.e2e import SCENARIOS

PAPER = (SCENARIOS / "paper.toml").read_text(encoding="utf-8")
ONE_LINE = 'profile = "robust"\n'
EPS, T = 2.5, 0.5


def _text(noise_m: float, robust: bool) -> str:
    head = "[defaults.car]\n"
    assert PAPER.count(head) == 1
    noise = f"sensor_noise_std_m = {noise_m!r}\n"
    text = PAPER.replace("sensor_noise_std_m = 0.0            # Gaussian position noise per axis\n",
                         "")
    return text.replace(head, head + (ONE_LINE if robust else "") + noise)


@dataclass(frozen=True)
class Figures:
    seed: int
    rms_m: float
    last10_rms_m: float
    max_m: float
    backward_steps: int
    reversal_guards: int
    diverged: bool


def run(seed: int, noise_m: float = 0.01, robust: bool = True) -> Figures:
    data = tomllib.loads(_text(noise_m, robust))
    data["scenario"]["seed"] = seed
    res = simulate(parse_scenario(data, "noisy.toml").to_sim_config(), truth=False)
    F, L = res.telemetry["F1"], res.telemetry["L"]
    t = F["t_s"]
    m = t >= T
    e = np.hypot(F["x_m"][m] - np.interp(t[m] - T, L["t_s"], L["x_m"]),
                 F["y_m"][m] - np.interp(t[m] - T, L["t_s"], L["y_m"]))
    te = t[m]
    after, last = te >= EPS, te >= te[-1] - 10.0
    step = (np.diff(F["x_m"]) * np.cos(F["theta_rad"][:-1])
            + np.diff(F["y_m"]) * np.sin(F["theta_rad"][:-1]))
    return Figures(seed, float(np.sqrt(np.mean(e[after] ** 2))),
                   float(np.sqrt(np.mean(e[last] ** 2))), float(e[after].max()),
                   int(np.sum(step <= 0.0)), int(res.guards["F1"]["reversal"]),
                   bool(np.any(F["mode"] == 3) or np.any(L["mode"] == 3)))


def _assert_bounded(f: Figures) -> None:
    print(f"\nseed {f.seed}: rms {f.rms_m * 1e3:.2f} mm, last 10 s {f.last10_rms_m * 1e3:.2f} mm, "
          f"max {f.max_m * 1e3:.1f} mm, backward steps {f.backward_steps}, reversal guards "
          f"{f.reversal_guards}, diverged {f.diverged}")
    assert not f.diverged
    assert f.backward_steps == 0 and f.reversal_guards == 0
    # measured over 20 seeds: max 70 mm (the start), rms ~10 mm, last 10 s ~7 mm
    assert f.max_m < 0.1 and f.rms_m < 0.02 and f.last10_rms_m < 0.01


def test_one_line_selects_the_profile_over_the_files_values() -> None:
    scn = parse_scenario(tomllib.loads(_text(0.01, robust=True)), "noisy.toml")
    for cid in ("L", "F1"):
        c = scn.car_config(cid)
        # paper.toml spells out (s + 20)^5, +-50 ms and m_from = "v_hat": the profile wins
        assert (c.observer.wn_radps, c.observer.p_radps) == (10.0, 10.0)
        assert c.reconstruction.half_window_s == 0.25 and c.follower.m_from == "unclutched"
        assert (c.limits.v_min_mps, c.limits.w_max_radps, c.limits.a_max_mps2) == (0.05, 3.0,
                                                                                 3.0)
        assert c.sensor_noise_std_m == 0.01
    paper = parse_scenario(tomllib.loads(_text(0.01, robust=False)), "noisy.toml")
    assert paper.car_config("F1").observer.wn_radps == 20.0
    # the resolved scenario keeps the profile and its values: it resolves to the same cars
    again = parse_scenario(scn.resolved_dict(), "resolved")
    assert again.to_sim_config() == scn.to_sim_config()


def test_the_papers_defaults_reverse_and_diverge_at_1cm() -> None:
    f = run(0, robust=False)
    print(f"\npaper's defaults, seed 0: diverged {f.diverged}, backward steps {f.backward_steps}")
    assert f.diverged and f.backward_steps > 0


@pytest.mark.parametrize("seed", [0, 1])
def test_the_robust_profile_is_bounded_at_1cm(seed: int) -> None:
    _assert_bounded(run(seed))


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_the_robust_profile_is_bounded_at_1cm_over_20_seeds() -> None:
    figures = [run(seed) for seed in range(20)]
    for f in figures:
        _assert_bounded(f)
    rms = np.array([f.rms_m for f in figures])
    last = np.array([f.last10_rms_m for f in figures])
    print(f"\n20 seeds at 1 cm: rms after eps mean {rms.mean() * 1e3:.2f} mm, worst "
          f"{rms.max() * 1e3:.2f} mm; last 10 s mean {last.mean() * 1e3:.2f} mm, worst "
          f"{last.max() * 1e3:.2f} mm; max {max(f.max_m for f in figures) * 1e3:.1f} mm; "
          f"reversals {sum(f.backward_steps > 0 or f.reversal_guards > 0 for f in figures)}")
