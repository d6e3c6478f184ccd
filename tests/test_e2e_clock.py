"""Unsynchronised clocks, end to end: a follower whose clock runs d ahead of the run clock tracks
the leader's path d ahead of where it should be, an along-track error of almost exactly v d
(docs/equations.md), and the run directory measures it
because telemetry rows carry the true run-clock time.

On a circle of radius r at angular rate w the error is the chord 2 r sin(w d / 2) = v d to
first order: 4 m, 0.5 rad/s, d = 5 ms -> 9.99999 mm, five hundred times the follower's steady
error with synchronised clocks (1.9e-5 m at 1 kHz).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from formation.rundir.directory import read_json, read_table
from tests.helpers.e2e import launch, stop_all, wait_exit

pytestmark = pytest.mark.integration

OFFSET_S = 0.005
RADIUS_M, OMEGA_RADPS, DELAY_S = 4.0, 0.5, 0.5
SPEED = RADIUS_M * OMEGA_RADPS
DURATION_S = 8.0

SCENARIO = f"""
[scenario]
name = "clock_offset"
duration_s = {DURATION_S}

[defaults.car]
clutch_eps_s = 0.5  # engage the disturbance estimate early: the reference turns onto the
                    # circle at t = T, and with the paper's 2.5 s clutch that transient lasts 6 s

[reference]
kind = "circle"
radius_m = {RADIUS_M}
omega_radps = {OMEGA_RADPS}

[[cars]]
id = "L"
role = "leader"
initial = {{ x_m = {RADIUS_M}, y_m = 0.0, theta_rad = {math.pi / 2}, v_mps = {SPEED} }}

[[cars]]
id = "F1"
role = "follower"
follows = "L"
delay_s = {DELAY_S}

[cars.initial]  # on the leader's straight pre-roll, T behind it: on its synchronised reference
x_m = {RADIUS_M}
y_m = {-SPEED * DELAY_S}
theta_rad = {math.pi / 2}
v_mps = {SPEED}

[cars.clock]
offset_s = {OFFSET_S}
"""


@pytest.mark.slow
def test_a_clock_offset_shows_up_as_an_along_track_error_of_v_d(tmp_path: Path) -> None:
    path = tmp_path / "clock_offset.toml"
    path.write_text(SCENARIO, encoding="utf-8")
    out = tmp_path / "run"
    run = launch(path, out)
    try:
        rc = wait_exit(run, 90.0)
        assert rc == 0, f"exit {rc}\n{run.stdout()[-3000:]}\n{run.stderr()[-3000:]}"
    finally:
        stop_all(run)
    fol = read_table(out / "cars" / "F1.parquet")
    lead = read_table(out / "cars" / "L.parquet")
    late = fol["t_s"] > DURATION_S - 2.0
    err = fol["err_local_m"][late]
    expected = 2 * RADIUS_M * math.sin(OMEGA_RADPS * OFFSET_S / 2)
    print(f"\nfollower along-track error with a {1e3 * OFFSET_S:g} ms clock offset: "
          f"mean {1e3 * float(np.mean(err)):.4f} mm, predicted {1e3 * expected:.4f} mm")
    # The steady error with synchronised clocks (~2e-5 m, up to ~1e-4 m with real loop timing)
    # adds to the chord: measured 10.03 mm; 2 % of 10 mm covers that six times over.
    assert float(np.mean(err)) == pytest.approx(expected, rel=0.02)
    assert float(np.max(err)) < 1.1 * expected
    # The error is along the track: the follower is ahead of p_L(t - T), on the circle.
    p = np.column_stack([fol["x_m"][late], fol["y_m"][late]])
    assert np.allclose(np.linalg.norm(p, axis=1), RADIUS_M, atol=5e-4)
    # The leader, on the shared clock, is unaffected.
    assert float(np.max(lead["err_local_m"][lead["t_s"] > DURATION_S - 2.0])) < 1e-3
    # Stamps are each car's own clock: the follower's receive clock is ahead by d, so the link
    # log's receive - source latency includes d, as it would between unsynchronised machines.
    metrics = read_json(out / "metrics.json")
    assert metrics["links"]["L->F1"]["bus_latency_p50_s"] > OFFSET_S
