"""A follower with no sample of its predecessor at t = 0 (a link slower than the pre-roll)
keeps driving its pre-roll line, says so, and engages at the first sample: no crash."""

from __future__ import annotations

import math

import numpy as np

from agents.harness import default_paper_config, simulate


class ConstantDelay:
    """A link that delivers every sample after a fixed delay (s)."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s

    def decide(self, t_s: float) -> list[float]:
        return [self.delay_s]


def test_follower_coasts_until_its_first_sample_then_engages() -> None:
    cfg = default_paper_config(duration_s=3.0, preroll_s=0.8)
    delay = 0.9  # the first pre-roll sample (t = -0.8 s) arrives at t = 0.1 s
    res = simulate(cfg, {("leader", "f1"): ConstantDelay(delay)})
    tel = res.telemetry["f1"]
    t = tel["t_s"]
    first = -0.8 + delay
    before = t < first - 1e-9
    assert before.sum() == int(round(first * 1000))  # 100 ticks without any sample
    # coasting: flagged stale, zero input, on the straight pre-roll line at the initial speed
    assert np.all(tel["stale"][before] == 1) and np.all(tel["mode"][before] == 1)
    assert np.all(tel["a_mps2"][before] == 0.0) and np.all(tel["w_radps"][before] == 0.0)
    init = next(c for c in res.config.cars if c.car_id == "f1").initial
    assert init is not None
    np.testing.assert_allclose(tel["v_mps"][before], init.v_mps, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tel["theta_rad"][before], init.theta_rad, rtol=0, atol=1e-12)
    straight_x = init.x_m + init.v_mps * math.cos(init.theta_rad) * t[before]
    np.testing.assert_allclose(tel["x_m"][before], straight_x, atol=1e-9)
    # then it engages: the law acts (non-zero input) and the counter holds the coasting ticks
    after = ~before
    assert np.any(tel["a_mps2"][after] != 0.0)
    assert res.guards["f1"]["stale_ticks"] >= int(before.sum())
    assert np.all(np.isfinite(tel["x_m"]))
