"""The restart state file, a restarted process's clock, and the link state after a router loss.

Pure logic (no bus): `BusLink` gets a fake ``session.info`` and a fake monotonic clock; the
restarted real-time loop runs a real `Car` against the real clock with no-op bus hooks.
"""

from __future__ import annotations

import math
import time
import tomllib
from types import SimpleNamespace

import numpy as np
import pytest

from agents.car import Car
from agents.config import with_duration
from bus.liveliness import BusLink
from bus.session import StopFlag
from formation.process.restart import RestartArgs, StateFile, read_state, run_restarted
from formation.scenario.document import parse_scenario
from formation.settings import load_settings
from tests.helpers.e2e import ROOT

PAPER = (ROOT / "scenarios" / "paper.toml").read_text(encoding="utf-8")


# ----------------------------------------------------------------------------- state file
def test_state_file_round_trip_and_corruption(tmp_path):
    path = tmp_path / "state.bin"
    sf = StateFile(path)
    sf.write(1.0, [9.0, 9.0, 9.0, 9.0])
    sf.write(20.001, [1.5, -2.25, 0.75, 2.0])  # overwrites in place
    sf.close()
    assert read_state(path) == (20.001, 1.5, -2.25, 0.75, 2.0)
    data = bytearray(path.read_bytes())
    data[14] ^= 0x10  # one flipped exponent bit of x: the checksum no longer matches
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="corrupt"):
        read_state(path)
    path.write_bytes(b"\0" * 10)
    with pytest.raises(ValueError, match="too short"):
        read_state(path)


# ------------------------------------------------------------------------------ bus link
class _Info:
    def __init__(self) -> None:
        self.up = True

    def routers_zid(self) -> list[str]:
        return ["r"] if self.up else []

    def peers_zid(self) -> list[str]:
        return []


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _link() -> tuple[BusLink, _Info, _Clock]:
    info, clock = _Info(), _Clock()
    return BusLink(SimpleNamespace(info=info), mono_fn=clock), info, clock


def test_link_down_and_back_is_settled_only_after_the_grace():
    link, info, clock = _link()
    info.up = False
    assert not link.connected() and link.losses == 1
    info.up = True
    for _ in range(10):  # the process runs on, checking its link
        clock.t += 0.1
        link.connected()
    assert link.connected() and not link.settled()  # just reconnected: the grace runs
    for _ in range(25):
        clock.t += 0.1
        link.connected()
    assert link.settled()


def test_final_flush_waits_for_the_link_only_after_a_loss():
    link, info, _ = _link()
    t0 = time.monotonic()
    assert link.wait_settled(1.0)  # never lost: at once
    info.up = False
    link.connected()
    assert not link.wait_settled(0.2, poll_s=0.01)  # down: waits, then says so
    assert time.monotonic() - t0 >= 0.2


# -------------------------------------------------------------------- restarted clock
def _host(tmp_path, t_epoch_ago_s: float, duration_s: float):
    scn = parse_scenario(tomllib.loads(PAPER), "paper.toml")
    sim = with_duration(scn.to_sim_config(), duration_s)
    cfg = next(c for c in sim.cars if c.car_id == "F1")
    state = tmp_path / "state-F1.bin"
    sf = StateFile(state)
    sf.write(0.1, [1.0, 2.0, 0.5, 1.9])
    sf.close()
    epoch = time.time() - t_epoch_ago_s
    tables = SimpleNamespace(cars=[], timing=[])
    proc = SimpleNamespace(
        sim=sim, settings=load_settings({"FORMATION_RT_PRIORITY": "off"}),
        car=Car(cfg, None, np.random.default_rng(0)), car_id="F1", preroll_s=1.0,
        chunk_s=0.1, report_s=0.5, stop=StopFlag(), tables=tables, state="waiting",
        t_last=math.nan, stale_ticks=0, clock_offset_s=0.0,
        clock_drift_ppm=0.0, car_index=1, flush_phase=0.5, scheduling="",
        restart=RestartArgs(str(state), 1, epoch), epoch_unix_s=math.nan,
        sender=SimpleNamespace(native_id=0), warm_up_telemetry=lambda: None,
        receive=lambda t, ta: None, publish_pose=lambda t, y: None,
        periodic=lambda st, rec: None, flush_tables=lambda: None,
        actuate=None, view=None)  # no ROS 2 body, no ROS 2 view
    return proc, epoch


def test_restarted_loop_starts_at_its_t0_not_through_the_freeze_skip(tmp_path):
    # A restart at t = 0.3 s (before FROZEN_S = 0.5 s) starts the loop at the next tick after
    # the clock's reading: not at tick 0 (the plant is already past it), and not through the
    # freeze-skip path (the timing table's skipped would be about t0 f).
    from bus.clock import RunClock

    proc, epoch = _host(tmp_path, 0.3, 0.8)
    run_restarted(proc, RunClock(epoch))
    rows = np.asarray(proc.tables.cars)
    t = rows[:, 0]
    f = proc.sim.timing.control_rate_hz
    assert not np.asarray(proc.tables.timing)[:, 5].any()  # no tick skipped
    assert 0.3 <= t[0] < 0.5 and abs(t[0] * f - round(t[0] * f)) < 1e-6
    assert np.allclose(np.diff(t), 1.0 / f)  # every tick from t0 on, none skipped
    assert t[-1] == pytest.approx(0.8 - 1.0 / f)
    # standing where the state file says, at speed 0
    assert tuple(rows[0, 1:5]) == (1.0, 2.0, 0.5, 0.0)
