"""The virtual clock (formation/process/virtual_clock.py): real car processes on a real Zenoh bus,
in simulated time, must give exactly the one-process harness's result, and never deadlock.

Equality is checked on what each side recorded: every column of ``cars/<id>.parquet`` (the
error columns too) and every link table must be identical; every car's error figures in
metrics.json must agree to 1e-9 relative (the issue's bound) and, the tables being exact
float64, the whole per-car and per-link metrics must in fact be identical. The failure tests
kill or freeze a car and require a clear error and no process left.
"""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from agents.schedule import Schedule
from formation.analysis.metrics_file import load_metrics
from formation.launch.inprocess import run_inprocess
from formation.process.virtual_clock import (
    HORIZON_WAIT_S,
    decode_horizon,
    encode_horizon,
    next_publish_lower_bound,
)
from formation.rundir.directory import ERROR_COLUMNS, read_table, table_exists
from formation.settings import SettingsError, load_settings
from tests.helpers.e2e import SCENARIOS, alive_children, launch, stop_all, wait_exit, wait_for

REL_TOL = 1e-9
ENV_WAIT = "FORMATION_VIRTUAL_WAIT_S"
ERROR_FIGURES = (
    "rms_error_m", "max_error_m", "rms_error_last10s_m", "global_rms_error_m",
    "global_max_error_m",
)


# --------------------------------------------------------------------------- pure logic
def test_horizon_message_round_trip() -> None:
    payload = encode_horizon(5, 0.05 - 2e-9, 4, 0.04, 1.25, -3.5)
    assert decode_horizon(payload) == (5, 0.05 - 2e-9, 4, 0.04, 1.25, -3.5)
    end = decode_horizon(encode_horizon(7, math.inf))
    assert not isinstance(end, str) and end[:3] == (7, math.inf, -1)


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\x00" * 52,
        encode_horizon(5, 0.05)[:-1],
        encode_horizon(5, 0.05).replace(b"HZN2", b"HZN9"),
        encode_horizon(5, math.nan, 4, 0.04, 1.0, 1.0),
        encode_horizon(5, 0.05, 3, 0.04, 1.0, 1.0),  # seq must be n - 1
        encode_horizon(5, 0.05, 4, 0.04, math.nan, 1.0),
        encode_horizon(5, 0.03, 4, 0.04, 1.0, 1.0),  # next before this one
        encode_horizon(-1, 0.05),
    ],
)
def test_hostile_horizon_payloads_are_rejected(payload: bytes) -> None:
    assert isinstance(decode_horizon(payload), str)


def test_horizon_is_a_lower_bound_of_the_harness_publish_tick() -> None:
    # The publish ticks of the one schedule (agents.schedule) that the harness runs.
    for f_ctrl, f_pub in ((1000.0, 100.0), (1000.0, 30.0), (250.0, 100.0), (997.0, 61.0)):
        dt = 1.0 / f_ctrl
        sched = Schedule(f_pub=f_pub, dt=dt, n_ticks=3000, j0=0)
        served, publishes = 0, 0  # index of the publish instant the next publish tick serves
        for k, t, next_pub in sched.ticks():
            if next_pub is None:
                continue
            assert served / f_pub <= t + 1e-9  # due (and, below, at its first tick)
            assert next_publish_lower_bound(served, f_pub) <= t
            # and tight: no earlier tick lies between the bound and the publish tick
            assert (k - 1) * dt < next_publish_lower_bound(served, f_pub) or k == 0
            served, publishes = next_pub, publishes + 1
        # every instant j / f_pub in [0, 3000 dt) is served exactly once (none skipped here)
        assert publishes == math.ceil(3000 * dt * f_pub - 1e-9)


def test_wait_override_is_validated() -> None:
    assert load_settings({}).virtual_wait_s == HORIZON_WAIT_S == 30.0
    assert load_settings({ENV_WAIT: "2.5"}).virtual_wait_s == 2.5
    assert load_settings({ENV_WAIT: ""}).virtual_wait_s == HORIZON_WAIT_S  # empty: unset
    for bad in ("x", "0", "-1", "nan", "inf"):
        with pytest.raises(SettingsError, match=ENV_WAIT):
            load_settings({ENV_WAIT: bad})


# --------------------------------------------------------------------------- system
def _assert_equal_runs(virtual: Path, inproc: Path, cars: list[str]) -> None:
    for cid in cars:
        a = read_table(virtual / "cars" / f"{cid}.parquet")
        b = read_table(inproc / "cars" / f"{cid}.parquet")
        assert set(a) == set(b)
        assert set(ERROR_COLUMNS) <= set(a)
        for col in a:
            assert np.array_equal(a[col], b[col], equal_nan=True), f"{cid}.{col} differs"
    links_v = sorted(p.name for p in (virtual / "links").iterdir())
    assert links_v == sorted(p.name for p in (inproc / "links").iterdir())
    for name in links_v:
        a, b = read_table(virtual / "links" / name), read_table(inproc / "links" / name)
        for col in a:
            assert np.array_equal(a[col], b[col], equal_nan=True), f"links/{name}.{col} differs"
    mv, mi = load_metrics(virtual), load_metrics(inproc)
    assert mv.run.mode == "distributed" and mv.run.clock == "virtual" and mv.realtime is None
    for cid in cars:
        for key in ERROR_FIGURES:
            x, y = getattr(mv.cars[cid], key), getattr(mi.cars[cid], key)
            if y is None:
                assert x is None, (cid, key)
                continue
            assert math.isfinite(y)
            assert abs(x - y) <= REL_TOL * abs(y), (cid, key, x, y)
    # Parquet tables are exact float64: the whole per-car and per-link metrics are identical,
    # but for what only the virtual run has: its cars' decoders (no rejection here)
    decoder = {"rejected", "rejected_total"}
    for name, lk in mv.links.items():
        assert lk.rejected == {} and lk.rejected_total == 0, name
        assert mi.links[name].rejected is None and mi.links[name].rejected_total is None
    assert _same(mv.model_dump(mode="json")["cars"], mi.model_dump(mode="json")["cars"])
    assert _same({n: lk.model_dump(mode="json", exclude=decoder) for n, lk in mv.links.items()},
                 {n: lk.model_dump(mode="json", exclude=decoder) for n, lk in mi.links.items()})


def _same(a: object, b: object) -> bool:
    """Equal JSON values, NaN equal to NaN."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


@pytest.mark.integration
def test_virtual_jitter_loss_equals_inprocess(tmp_path: Path) -> None:
    scenario = SCENARIOS / "jitter_loss.toml"
    run = launch(scenario, tmp_path / "virtual", "--clock", "virtual", "--duration", "4")
    rc = wait_exit(run, 120)
    assert rc == 0, f"{run.stdout()[-2000:]}\n{run.stderr()[-2000:]}"
    assert "x real time" in run.stdout()
    inproc = run_inprocess(scenario, tmp_path / "inproc", duration_s=4.0, plots=False)
    _assert_equal_runs(tmp_path / "virtual", inproc, ["L", "F1"])
    links = read_table(tmp_path / "virtual" / "links" / "L__F1.parquet")
    assert 0 < links["dropped"].sum() < len(links["dropped"])  # the impairment really acted


def _generated_chain(tmp_path: Path, n: int) -> Path:
    """chain5.toml with n followers (until scenarios/chain20.toml exists)."""
    text = (SCENARIOS / "chain5.toml").read_text()
    head = text.split('[[cars]]\nid = "F1"')[0].replace('name = "chain5"', f'name = "chain{n}g"')
    ids = ["L"] + [f"F{i}" for i in range(1, n + 1)]
    cars = "".join(
        f'[[cars]]\nid = "{ids[i]}"\nrole = "follower"\nfollows = "{ids[i - 1]}"\n\n'
        for i in range(1, n + 1)
    )
    path = tmp_path / f"chain{n}g.toml"
    path.write_text(head + cars)
    return path


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(900)
def test_virtual_chain20_equals_inprocess(tmp_path: Path) -> None:
    shipped = SCENARIOS / "chain20.toml"
    scenario = shipped if shipped.exists() else _generated_chain(tmp_path, 20)
    # the whole 40 s: the end of a long run under 21 saturating processes is where a final
    # chunk was lost (before the recorder's receipts, formation/process/delivery.py)
    run = launch(scenario, tmp_path / "virtual", "--clock", "virtual")
    rc = wait_exit(run, 600)
    assert rc == 0, f"{run.stdout()[-2000:]}\n{run.stderr()[-2000:]}"
    inproc = run_inprocess(scenario, tmp_path / "inproc", plots=False)
    cars = load_metrics(tmp_path / "virtual").chain
    assert len(cars) == 21
    _assert_equal_runs(tmp_path / "virtual", inproc, cars)


@pytest.mark.integration
def test_virtual_run_stops_when_a_car_dies(tmp_path: Path) -> None:
    run = launch(SCENARIOS / "chain3.toml", tmp_path / "run", "--clock", "virtual",
                 "--duration", "3000")
    try:
        pids = wait_for(lambda: (p := run.pids()) and "car-F2" in p and p, 60, "processes")
        wait_for(lambda: table_exists(tmp_path / "run" / "cars" / "F2.parquet"), 60,
                 "F2 running")
        t0 = time.monotonic()
        os.kill(pids["car-F1"], signal.SIGKILL)
        rc = wait_exit(run, 60)
        assert rc == 1, f"{rc}\n{run.stderr()[-2000:]}"
        assert "car-F1" in run.stderr() and "exited" in run.stderr()
        assert time.monotonic() - t0 < 30
        assert not alive_children(pids)
    finally:
        stop_all(run)


@pytest.mark.integration
@pytest.mark.slow
def test_virtual_run_stops_when_a_car_hangs(tmp_path: Path) -> None:
    run = launch(SCENARIOS / "paper.toml", tmp_path / "run", "--clock", "virtual",
                 "--duration", "3000", env={ENV_WAIT: "2"})  # the launcher's, so its cars'
    try:
        pids = wait_for(lambda: (p := run.pids()) and "car-F1" in p and p, 60, "processes")
        wait_for(lambda: table_exists(tmp_path / "run" / "cars" / "F1.parquet"), 60,
                 "F1 running")
        os.kill(pids["car-L"], signal.SIGSTOP)  # frozen, not dead: only F1 can tell
        try:
            rc = wait_exit(run, 60)
        finally:
            try:
                os.kill(pids["car-L"], signal.SIGCONT)
            except ProcessLookupError:
                pass
        assert rc == 1, f"{rc}\n{run.stderr()[-2000:]}"
        assert "car-F1" in run.stderr()
        log = (tmp_path / "run" / "log" / "car-F1.log").read_text()
        assert "no progress from L" in log and "hung or died" in log
        wait_for(lambda: not alive_children(pids), 20, "every process gone")
    finally:
        stop_all(run)
