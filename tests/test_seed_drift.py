"""A car draws the same sensor noise in the one-process harness and in its own process.

The file lists the cars out of chain order (F2 follows F1 but comes first), which is where the
two runners used to disagree (one seeded by chain position, the other by file position).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np

from agents import harness
from agents.car import Car
from bus.session import StopFlag
from formation.process.car import CarProcess
from formation.scenario.document import load_scenario

SCENARIO = """
[scenario]
name = "seeds"
duration_s = 0.05
seed = 7

[defaults.car]
sensor_noise_std_m = 0.01

[[cars]]
id = "F2"
role = "follower"
follows = "F1"

[[cars]]
id = "L"
role = "leader"
initial = { x_m = 2.3, y_m = -0.3, theta_rad = 1.2707963267948966, v_mps = 0.4 }

[[cars]]
id = "F1"
role = "follower"
follows = "L"
"""


def _state(car: Car) -> dict[str, Any]:
    rng = car.sensor.rng
    assert isinstance(rng, np.random.Generator)
    return copy.deepcopy(rng.bit_generator.state)


def test_harness_and_car_process_seed_each_car_alike(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "s.toml"
    path.write_text(SCENARIO, encoding="utf-8")
    scn = load_scenario(path)
    assert scn.chain_order() != scn.car_ids  # the case that drifted

    in_harness: dict[str, dict[str, Any]] = {}

    class Recording(Car):
        def __init__(self, cfg, reference, rng, **kwargs) -> None:
            super().__init__(cfg, reference, rng, **kwargs)
            in_harness[cfg.car_id] = _state(self)

    monkeypatch.setattr(harness, "Car", Recording)
    harness.simulate(scn.to_sim_config())
    assert set(in_harness) == set(scn.car_ids)

    states = {}
    for cid in scn.car_ids:
        proc = CarProcess(scn, cid, "run", None, StopFlag())  # type: ignore[arg-type]
        states[cid] = _state(proc.car)
        assert states[cid] == in_harness[cid], cid
    # and the cars draw different noise from one another
    keys = [str(s["state"]) for s in states.values()]
    assert len(set(keys)) == len(keys)
