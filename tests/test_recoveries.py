"""metrics.json ``recoveries`` and ``final_speed_mps`` (formation/analysis/recoveries.py), and the
shaded loss intervals of the time plot."""

from __future__ import annotations

import math

import numpy as np

from formation.analysis.plots import plot_run
from formation.analysis.recoveries import loss_intervals, recovery_events
from formation.launch.inprocess import write_result
from formation.rundir.directory import RunDirectory
from tests.helpers.outage import T_LOST, T, local_error, run_outage


def test_recoveries_of_a_3s_outage(tmp_path):
    res = run_outage(3.0)
    run = RunDirectory(tmp_path / "run")
    run.write_scenario(text="# test\n")
    metrics = write_result(run, res)
    f1 = metrics.cars["F1"]
    assert metrics.cars["L"].recoveries == []  # its computer never stopped
    rec = f1.recoveries
    print(f"\nrecoveries {rec}, final speed {f1.final_speed_mps}")
    assert len(rec) == 1
    r = rec[0]
    # Ground truth from the link table: the last sample before the outage, the first after.
    assert math.isclose(r.lost_s, T_LOST - 0.01, abs_tol=1e-9)
    assert math.isclose(r.returned_s, T_LOST + 3.0, abs_tol=1e-9)
    # The follower noticed when t - T passed the newest sample, and resumed when it reached the
    # first sample after the gap.
    assert abs(r.detected_s - (T_LOST - 0.01 + T)) <= 2e-3
    assert abs(r.resumed_s - (T_LOST + 3.0 + T)) <= 2e-3
    # time_to_1mm_s against an independent computation (np.interp of the true positions).
    t, e = local_error(res)
    above = np.nonzero((t >= r.returned_s) & (e >= 1e-3))[0]
    assert abs(r.time_to_1mm_s - (t[above[-1]] + 1e-3 - r.returned_s)) < 2e-3
    assert 0.0 < r.time_to_1mm_s <= 10.0
    assert abs(r.max_error_m - e[t >= r.lost_s].max()) < 1e-6
    assert abs(f1.final_speed_mps - 2.0) < 1e-2
    # The time plot shades [lost_s, resumed_s].
    assert loss_intervals(f1, metrics.end_s) == [(r.lost_s, r.resumed_s)]
    paths = plot_run(run.path)
    assert any(p.name == "time.png" and p.stat().st_size > 0 for p in paths)


def test_a_predecessor_that_never_returns():
    t = np.arange(0, 30000) * 1e-3
    mode = np.where(t < 20.5, 0, np.where(t < 21.0, 1, 2))
    tel = {"t_s": t, "mode": mode, "v_mps": np.maximum(0.0, 2.0 - np.maximum(0, t - 21.0))}
    src = np.arange(0, 2001) * 0.01  # samples up to 20.0 s, then nothing
    link = {"t_source_s": src, "dropped": np.zeros(src.size, dtype=np.int64)}
    err = np.where(t < 20.5, 1e-5, 1.0)
    (r,) = recovery_events(tel, err, link)
    assert r.lost_s == 20.0 and r.returned_s is None and r.resumed_s is None
    assert r.time_to_1mm_s is None and abs(r.detected_s - 20.5) < 1e-9
    assert r.max_error_m == 1.0
    # A dropped sample is not a delivered one: a window of drops is a loss too.
    dropped = ((src > 10.0) & (src < 11.0)).astype(np.int64)
    link2 = {"t_source_s": src, "dropped": dropped}
    events = recovery_events(tel, err, link2)
    assert len(events) == 2 and events[0].lost_s == 10.0
    assert math.isclose(events[0].returned_s, 11.0)
    assert events[0].detected_s is None  # the follower never left track in [10, 20]
    assert events[0].time_to_1mm_s == 0.0  # never above 1 mm after the return


def test_recovery_verdict_names_each_car_that_did_not_recover():
    from formation.analysis.metrics_model import CarMetrics, Recovery
    from formation.analysis.recoveries import recovery_verdict

    def car(t_end=40.0, rec=(), v=2.0, div=None, follows=None):
        # only what the verdict reads (model_construct: no other field is needed here)
        return CarMetrics.model_construct(t_end_s=t_end, recoveries=list(rec),
                                          final_speed_mps=v, diverged=div is not None,
                                          diverged_at_s=div, follows=follows)

    def loss(returned_s, time_to_1mm_s):
        return Recovery(lost_s=20.0, returned_s=returned_s, detected_s=20.5, resumed_s=None,
                        time_to_1mm_s=time_to_1mm_s, max_error_m=0.1)

    back, never, gone = loss(23.0, 6.3), loss(23.0, None), loss(None, None)
    ok = recovery_verdict({"L": car(), "F1": car(rec=[back])}, 40.0)
    assert ok.ok and ok.not_recovered == {}
    bad = recovery_verdict({"L": car(t_end=23.004), "F1": car(rec=[never]),
                            "F2": car(rec=[gone], v=1.5), "F3": car(rec=[gone], v=0.0),
                            "F4": car(div=25.0), "F5": car(div=5.0)}, 40.0)
    why = bad.not_recovered
    assert not bad.ok and set(why) == {"L", "F1", "F2", "F4"}
    assert "stopped at t = 23.004 s" in why["L"] and "not back within 1 mm" in why["F1"]
    assert "not at rest" in why["F2"] and "diverged" in why["F4"]
    # a declared kill ends its telemetry by design; F5 diverged before any loss (not a fault's)
    assert recovery_verdict({"L": car(t_end=20.0), "F1": car(rec=[gone], v=0.0)}, 40.0,
                            killed=frozenset({"L"})).ok
    # F1 killed for good: F2's predecessor is gone, F3's (F2) came back but rests: both must
    # rest, neither can track a car at rest within 1 mm
    chain = {"L": car(), "F1": car(t_end=20.0, follows="L"),
             "F2": car(rec=[gone], v=0.0, follows="F1"),
             "F3": car(rec=[never], v=0.02, follows="F2")}
    assert recovery_verdict(chain, 40.0, killed=frozenset({"F1"})).ok
    chain["F3"] = car(rec=[never], v=1.0, follows="F2")
    creeping = recovery_verdict(chain, 40.0, killed=frozenset({"F1"}))
    assert set(creeping.not_recovered) == {"F3"}
    assert "killed for good" in creeping.not_recovered["F3"]


def test_a_car_behind_one_killed_for_good_is_stranded_not_its_leader() -> None:
    """F2 killed for good in L <- F1 <- F2 <- F3 <- F4: F3 and F4 are stranded (they must rest),
    F1 and L are not; a cycle in ``follows`` does not loop."""
    from types import SimpleNamespace

    from formation.analysis.recoveries import stranded_cars

    chain = {"L": None, "F1": "L", "F2": "F1", "F3": "F2", "F4": "F3"}
    cars = {c: SimpleNamespace(follows=f) for c, f in chain.items()}
    assert stranded_cars(cars, frozenset({"F2"})) == {"F3", "F4"}  # type: ignore[arg-type]
    assert stranded_cars(cars, frozenset()) == frozenset()  # type: ignore[arg-type]
    loop = {"A": SimpleNamespace(follows="B"), "B": SimpleNamespace(follows="A")}
    assert stranded_cars(loop, frozenset({"C"})) == frozenset()  # type: ignore[arg-type]
