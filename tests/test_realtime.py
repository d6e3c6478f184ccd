"""Overload is never silent (formation/analysis/realtime.py) and the real-time loop's input rule
(formation/process/rt_loop.py, bus/subscription.py): a follower uses only the samples that had
arrived by its tick's own time.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bus.messages import PoseSample
from bus.session import EmbeddedRouter, open_session
from bus.subscription import PosePublisher, PoseSubscriber
from formation.analysis.metrics_file import load_metrics
from formation.analysis.realtime import (
    LAG_BOUND_S,
    LATE_FRACTION_MAX,
    check_realtime,
    realtime_metrics,
)
from formation.exit_codes import ExitCode
from formation.process.host_steal import read_steal_s
from formation.process.rt_loop import (
    ENV_PRIORITY,
    GcPauses,
    apply_rt_options,
    arrival_stamp,
    auto_fifo,
    freeze_startup,
    tick_offset,
    wake_offsets,
    warm_up,
)
from formation.settings import SettingsError, load_settings
from tests.helpers.e2e import SCENARIOS, launch, wait_exit

ENV_CPUS, ENV_PIN = "FORMATION_RT_CPUS", "FORMATION_RT_PIN"
ENV_GC_FREEZE, ENV_WAKE = "FORMATION_RT_GC_FREEZE", "FORMATION_RT_WAKE_ROTATE"


def _timing(lateness: np.ndarray, rate_hz: float = 1000.0) -> dict[str, np.ndarray]:
    n = lateness.size
    t = np.arange(n) / rate_hz
    return {"tick": np.arange(n, dtype=float), "t_s": t, "lateness_s": lateness,
            "compute_s": np.full(n, 5e-5), "sample_to_actuation_s": np.full(n, 1e-5),
            "skipped": np.zeros(n)}


# --------------------------------------------------------------------------- verdict
def test_a_car_on_time_holds_real_time() -> None:
    rng = np.random.default_rng(1)
    rt = realtime_metrics({"L": _timing(rng.uniform(0, 2e-4, 5000))}, {"L": 1000.0})
    assert rt.ok is True and rt.cars["L"].ok is True
    assert rt.cars["L"].late_ticks == 0
    assert rt.cars["L"].tick_period_max_s < 1.3e-3


def test_too_many_late_ticks_or_one_long_lag_fail() -> None:
    n = 10000
    lat = np.zeros(n)
    lat[: int(n * LATE_FRACTION_MAX) + 5] = 1.5e-3  # just over the late-tick bound
    one_lag = np.zeros(n)
    one_lag[500] = LAG_BOUND_S * 1.2  # a single stall beyond the lag bound
    rt = realtime_metrics({"A": _timing(lat), "B": _timing(one_lag), "C": _timing(np.zeros(n))},
                          {"A": 1e3, "B": 1e3, "C": 1e3})
    assert rt.ok is False
    assert not rt.cars["A"].ok and not rt.cars["B"].ok and rt.cars["C"].ok
    assert rt.cars["A"].late_fraction > LATE_FRACTION_MAX


def test_ticks_skipped_after_a_freeze_count_as_late() -> None:
    table = _timing(np.zeros(1000))
    table["skipped"][10] = 50.0  # the loop jumped over 50 ticks before tick 10 (frozen)
    car = realtime_metrics({"L": table}, {"L": 1000.0}).cars["L"]
    assert car.late_ticks == 50 and car.ticks == 1050 and not car.ok


def test_a_car_without_timing_fails() -> None:
    rt = realtime_metrics({}, {"L": 1000.0})
    assert rt.ok is False and rt.cars["L"].ticks == 0


def test_the_warning_names_the_cars_and_strict_exits_3() -> None:
    rt = realtime_metrics({"L": _timing(np.zeros(100)), "F2": _timing(np.full(100, 0.2))},
                          {"L": 1e3, "F2": 1e3})
    said: list[str] = []
    assert check_realtime(rt, False, said.append) == 0
    assert check_realtime(rt, True, said.append) == ExitCode.NOT_REALTIME
    assert "real time" in said[0] and "F2" in said[0] and "L (" not in said[0]
    quiet: list[str] = []
    ok = realtime_metrics({"L": _timing(np.zeros(100))}, {"L": 1e3})
    assert check_realtime(ok, True, quiet.append) == 0 and not quiet
    assert check_realtime(None, True, quiet.append) == ExitCode.NOT_REALTIME and quiet


def test_rt_options_are_validated() -> None:
    # never the default (auto) here: it could make this test process SCHED_FIFO
    off = f"time-shared ({ENV_PRIORITY}=off)"
    assert apply_rt_options(load_settings({ENV_PRIORITY: "off"}), 2, 1e3) == [off]
    assert apply_rt_options(load_settings({ENV_PRIORITY: " OFF "}), 2, 1e3) == [off]
    assert apply_rt_options(load_settings({ENV_PRIORITY: "0"}), 2, 1e3) == [off]
    assert load_settings({ENV_PRIORITY: "99"}).rt_priority == 99
    assert load_settings({ENV_CPUS: "1, 0,1"}).rt_cpus == (0, 1)
    for env in ({ENV_PRIORITY: "x"}, {ENV_PRIORITY: "-1"}, {ENV_PRIORITY: "100"},
                {ENV_CPUS: "a,b"}, {ENV_CPUS: "-1"}, {ENV_CPUS: ","}):
        with pytest.raises(SettingsError, match=next(iter(env))):
            load_settings(env)


def test_auto_fifo_only_when_the_cars_fit_the_cpus() -> None:
    assert auto_fifo(2, 1000.0, cpus=2)[0]  # the paper pair
    assert auto_fifo(6, 1000.0, cpus=2)[0]  # chain5
    assert not auto_fifo(21, 1000.0, cpus=2)[0]  # chain20 at 1 kHz would starve the rest
    assert not auto_fifo(21, 100.0, cpus=2)[0]  # 21 FIFO cars starved the router at 250 Hz
    assert auto_fifo(21, 100.0, cpus=8)[0]
    fits, why = auto_fifo(21, 1000.0, cpus=2)
    assert "21 cars" in why and "over" in why
    before = os.sched_getscheduler(0)
    done = apply_rt_options(load_settings({}), 21, 1000.0)  # auto, does not fit: unchanged
    assert done[0].startswith("time-shared (auto:") and os.sched_getscheduler(0) == before


def test_auto_fifo_counts_only_the_cpus_the_process_may_use() -> None:
    # FORMATION_RT_CPUS (or a cgroup cpuset) narrows the CPUs: chain5 at 1 kHz needs about
    # 1.2 CPUs, so on one allowed CPU it must stay time-shared whatever the machine has.
    code = ("import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
            "from formation.process.rt_loop import auto_fifo; print(auto_fifo(6, 1000.0)[0])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


_PROBE = """
import os, sys, threading
from formation.process.rt_loop import apply_rt_options
from formation.settings import default_settings
if sys.argv[1] == "drop" and os.geteuid() == 0:
    os.setgid(65534); os.setuid(65534)  # an unprivileged process: FIFO is refused
ev = threading.Event()
bg = threading.Thread(target=ev.wait)
bg.start()
print(apply_rt_options(default_settings(), 2, 1000.0, background=(bg.native_id,))[0])
print(os.sched_getscheduler(0) == os.SCHED_FIFO)
print(os.sched_getscheduler(bg.native_id), os.sched_getparam(bg.native_id).sched_priority)
ev.set()
"""


@pytest.mark.parametrize("who", ["as_is", "drop"])
def test_default_scheduling_is_fifo_where_permitted_and_falls_back_cleanly(who: str) -> None:
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", _PROBE, who], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=60)
    assert res.returncode == 0, res.stderr
    applied, is_fifo, bg_sched = res.stdout.split("\n")[:3]
    permitted = who == "as_is" and os.geteuid() == 0
    if permitted:
        assert applied.startswith("SCHED_FIFO 10") and "auto" in applied and is_fifo == "True"
        # the background thread (telemetry sender): FIFO one below the control thread
        assert "1 at 9" in applied and bg_sched == f"{os.SCHED_FIFO} 9"
    elif who == "drop" or os.geteuid() != 0:
        assert applied.startswith("time-shared (SCHED_FIFO refused") and is_fifo == "False"
        assert bg_sched == f"{os.SCHED_OTHER} 0"


_PIN_PROBE = """
import os, threading
from formation.process.rt_loop import apply_rt_options
from formation.settings import load_settings
ev = threading.Event()
bg = threading.Thread(target=ev.wait)
bg.start()
print(apply_rt_options(load_settings({"FORMATION_RT_PIN": "1", "FORMATION_RT_PRIORITY": "20"}),
                       2, 1000.0, slot=1))
print(sorted(os.sched_getaffinity(0)), sorted(os.sched_getaffinity(bg.native_id)))
print(os.sched_getparam(0).sched_priority, os.sched_getparam(bg.native_id).sched_priority)
ev.set()
"""


@pytest.mark.skipif(os.geteuid() != 0 or len(os.sched_getaffinity(0)) < 2,
                    reason="needs SCHED_FIFO (root) and two CPUs")
def test_pinning_puts_the_control_thread_alone_on_its_cpu_above_the_others() -> None:
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", _PIN_PROBE], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=60)
    assert res.returncode == 0, res.stderr
    applied, cpus, prios = res.stdout.split("\n")[:3]
    allowed = sorted(os.sched_getaffinity(0))
    own = allowed[1 % len(allowed)]
    assert cpus == f"{[own]} {sorted(set(allowed) - {own})}"
    assert prios == "20 19" and f"control thread on CPU {own}" in applied


@pytest.mark.parametrize("name", [ENV_PIN, ENV_GC_FREEZE, ENV_WAKE])
def test_the_switches_read_one_boolean_grammar_and_a_bad_value_names_the_variable(
        name: str) -> None:
    field = name.removeprefix("FORMATION_").lower()
    for text, value in (("1", True), ("yes", True), ("On", True), ("true", True),
                        ("0", False), ("no", False), ("OFF", False), ("false", False)):
        assert getattr(load_settings({name: text}), field) is value, text
    for bad in ("2", "maybe", "-1"):
        with pytest.raises(SettingsError, match=name):
            load_settings({name: bad})
    assert not load_settings({}).rt_pin


def test_arrival_stamp_rule() -> None:
    assert arrival_stamp(1.0002, 1.0, 5e-4) == 1.0  # woke on time: arrived by the tick
    assert arrival_stamp(1.0070, 1.0, 5e-4) == 1.0070  # a late tick: stamped as it is


# --------------------------------------------------------------------------- on the bus
@pytest.mark.integration
def test_a_sample_taken_by_a_late_tick_waits_for_a_tick_past_its_arrival() -> None:
    with EmbeddedRouter() as router, open_session(router.peer_settings()) as s:
        sub = PoseSubscriber(s, "formation/t9/car/L/pose", "L")
        pub = PosePublisher(s, "formation/t9/car/L/pose")
        try:
            assert pub.wait_for_subscribers(5.0)
            pub.put(PoseSample(car_id="L", seq=0, t_source_s=0.9, x_m=1.0, y_m=2.0))
            deadline = time.monotonic() + 5.0
            held: list = []
            while time.monotonic() < deadline and not sub.pending:
                held += sub.drain(1.0, arrival_s=1.5)  # tick t = 1.0 running at 1.5
                time.sleep(0.002)
            assert held == [] and sub.pending == 1
            assert sub.drain(1.001, arrival_s=1.5001) == []  # still before its arrival
            got = sub.drain(1.5, arrival_s=1.5)
            assert len(got) == 1
            assert got[0].t_arrival_s == 1.5 and got[0].t_receive_s == 1.5
            log = sub.take_log()
            assert log["t_arrival_s"].tolist() == [1.5] and log["t_receive_s"].tolist() == [1.5]
        finally:
            pub.close()
            sub.close()


@pytest.mark.integration
def test_an_overloaded_run_warns_and_strict_exits_3(tmp_path: Path) -> None:
    # 20 kHz control: a tick costs about its 50 us period or more here, so the loop falls
    # behind again and again (and catches up after the end): the run must say so.
    text = (SCENARIOS / "paper.toml").read_text()
    assert "control_rate_hz = 1000.0" in text
    path = tmp_path / "overload.toml"
    path.write_text(text.replace("control_rate_hz = 1000.0", "control_rate_hz = 20000.0"))
    run = launch(path, tmp_path / "run", "--duration", "0.5", "--strict-realtime")
    rc = wait_exit(run, 120)
    err = run.stderr()
    assert rc == ExitCode.NOT_REALTIME, f"{rc}\n{run.stdout()[-2000:]}\n{err[-2000:]}"
    assert "real time" in err and "L (" in err and "F1 (" in err
    metrics = load_metrics(tmp_path / "run")
    rt = metrics.realtime
    assert rt is not None and rt.ok is False
    for car in ("L", "F1"):
        c = rt.cars[car]
        # every tick of the 0.5 s either ran (caught up) or, behind by more than FROZEN_S (taken
        # for a freeze), was skipped and counted as such: none goes unaccounted
        assert c.ticks == 10000 and 0 <= c.skipped_ticks < 10000
        assert not c.ok
        assert c.late_fraction > LATE_FRACTION_MAX or c.lag_max_s > LAG_BOUND_S
        rt_info = metrics.run.final_reports[car].runtime  # the car's own account
        assert rt_info.scheduling and rt_info.telemetry_sent >= 3  # warm-up + data
        if read_steal_s() is not None:  # measured over the car's loop (process/host_steal.py)
            assert 0.0 <= rt_info.host_steal_fraction <= 1.0
        lost = (rt_info.telemetry_lost_cars, rt_info.telemetry_lost_links,
                rt_info.telemetry_lost_timing)
        assert lost == (None, None, None)


def test_warm_up_leaves_the_real_car_untouched() -> None:
    from formation.scenario.document import load_scenario

    sim = load_scenario(SCENARIOS / "paper.toml").to_sim_config()
    for cfg in sim.cars:
        warm_up(cfg, sim, ticks=5)  # leader and follower paths (the follower engages)
    assert load_settings({}).rt_gc_freeze and not load_settings({ENV_GC_FREEZE: "0"}).rt_gc_freeze
    assert freeze_startup(False) is False


def test_gc_pauses_are_recorded_per_generation() -> None:
    import gc

    with GcPauses() as p:
        gc.collect(0)
        gc.collect(2)
    assert p.count[0] >= 1 and p.count[2] >= 1 and p.max_s[2] > 0.0
    assert p not in gc.callbacks and "gen2" in p.summary()


def test_the_flushes_fall_between_publish_instants() -> None:
    # flush ticks k: (k + 1 + off) % 100 == 0; publish instants every 10th tick (k % 10 == 0)
    for n in (2, 6, 21):
        ks = [(-1 - tick_offset(i / n, 100, 10)) % 100 for i in range(n)]
        assert all(3 <= k % 10 <= 6 for k in ks), ks  # never next to a publish instant
        assert len(set(ks)) == min(n, 20)  # spread: distinct ticks as long as there is room
    assert (-1 - tick_offset(0.0, 500, 10)) % 10 not in (9, 0, 1)  # the reports too
    assert tick_offset(0.5, 100, 3) == tick_offset(0.5, 100)  # 3 does not divide 100: no slots


def test_rotated_wake_ups_give_every_car_every_rank() -> None:
    table = [wake_offsets(True, 6, i) for i in range(6)]
    for k in range(6):  # at every tick the six cars wake at six distinct offsets
        assert sorted(t[k] for t in table) == pytest.approx([j * 20e-6 for j in range(6)])
    for t in table:  # and every car is last once in six ticks, never more than 100 us late
        assert max(t) == pytest.approx(100e-6) and sorted(t) == sorted(table[0])
    assert max(wake_offsets(True, 21, 0)) == pytest.approx(100e-6)  # spread capped
    assert load_settings({}).rt_wake_rotate is True  # the default
    assert wake_offsets(False, 6, 0) == (0.0,)
    assert wake_offsets(True, 1, 0) == (0.0,)


def test_the_cars_flush_at_different_ticks() -> None:
    from bus.session import StopFlag
    from formation.process.car import CarProcess
    from formation.scenario.document import load_scenario

    scn = load_scenario(SCENARIOS / "chain5.toml")
    phases = [CarProcess(scn, c, "r", None, StopFlag()).flush_phase  # type: ignore[arg-type]
              for c in scn.car_ids]
    offsets = sorted(tick_offset(p, 100) for p in phases)
    assert len(set(offsets)) == len(scn.car_ids) == 6 and 0 <= offsets[0] and offsets[-1] < 100
    assert min(b - a for a, b in zip(offsets, offsets[1:], strict=False)) >= 100 // 6
