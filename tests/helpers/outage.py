"""The one-process outage run shared by the outage and recovery tests."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from agents.harness import simulate
from bus.impairment import ImpairmentConfig, LinkImpairment
from formation.scenario.document import load_scenario
from tests.helpers.e2e import SCENARIOS

PAPER = SCENARIOS / "paper.toml"

T_LOST = 25.0


T = 0.5


@functools.cache
def run_outage(duration_s: float):
    scn = load_scenario(PAPER)
    cfg = scn.to_sim_config()
    end = T_LOST + duration_s + 12.0
    cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, duration_s=end))
    link = LinkImpairment(ImpairmentConfig(outages=((T_LOST, T_LOST + duration_s),)), seed=1)
    return simulate(cfg, {("L", "F1"): link})


def local_error(res) -> tuple[np.ndarray, np.ndarray]:
    F, L = res.telemetry["F1"], res.telemetry["L"]
    t = F["t_s"]
    lx = np.interp(t - T, L["t_s"], L["x_m"])
    ly = np.interp(t - T, L["t_s"], L["y_m"])
    return t, np.hypot(F["x_m"] - lx, F["y_m"] - ly)
