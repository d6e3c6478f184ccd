"""Kill, pause and restart of a car's computer in one process (``--inprocess``,
agents/computer_faults.py), judged from ground truth: faults.csv, the true states of the
telemetry, and the local errors recomputed here from both cars' true positions."""

from __future__ import annotations

import csv
import json
import tomllib

import numpy as np
import pytest

from formation.launch.inprocess import run_inprocess
from formation.rundir.directory import read_table
from formation.scenario.document import parse_scenario
from tests.helpers.e2e import ROOT

PAPER = (ROOT / "scenarios" / "paper.toml").read_text(encoding="utf-8")
F2 = '\n[[cars]]\nid = "F2"\nrole = "follower"\nfollows = "F1"\ndelay_s = 0.5\n'
T = 0.5


def _run(tmp_path, faults: str, duration_s: float, chain: bool = False):
    text = PAPER.replace("duration_s = 40.0", f"duration_s = {duration_s}")
    text += (F2 if chain else "") + "\n" + faults
    scn = parse_scenario(tomllib.loads(text), "faults.toml")
    out = run_inprocess(scn, tmp_path / "run", plots=False)
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    tel = {c: read_table(out / "cars" / f"{c}.parquet") for c in scn.car_ids}
    return out, rows, tel


def _local_error(tel, car: str, pred: str) -> tuple[np.ndarray, np.ndarray]:
    F, P = tel[car], tel[pred]
    t = F["t_s"]
    return t, np.hypot(F["x_m"] - np.interp(t - T, P["t_s"], P["x_m"]),
                       F["y_m"] - np.interp(t - T, P["t_s"], P["y_m"]))


def _time_to_1mm(t: np.ndarray, e: np.ndarray, t_back: float) -> float | None:
    after = t >= t_back
    above = np.nonzero(after & (e >= 1e-3))[0]
    if above.size == 0:
        return 0.0
    return None if above[-1] + 1 >= t.size else float(t[above[-1] + 1] - t_back)


def test_leader_killed_in_one_process_follower_rests_at_once(tmp_path):
    out, rows, tel = _run(tmp_path, '[[faults]]\ncar = "L"\nkind = "kill"\nat_s = 20.0\n', 30.0)
    assert [(r["action"], float(r["t_applied_s"])) for r in rows] == [("kill", 20.0)]
    assert tel["L"]["t_s"][-1] < 20.0  # the dead computer records nothing more
    F = tel["F1"]
    t, mode, v = F["t_s"], F["mode"], F["v_mps"]
    i = int(np.searchsorted(t, 20.0))
    # the liveliness equivalent: at rest from the kill's tick on, although 0.5 s of the
    # delayed reference was still valid
    assert np.all(mode[i - 5:i] == 0) and np.all(mode[i:] == 2)
    assert float(v.min()) >= 0.0 and float(np.max(v[i:])) <= float(v[i])
    assert float(v[-1]) <= 0.05


@pytest.mark.slow
def test_leader_paused_in_one_process_plant_moves_on(tmp_path):
    out, rows, tel = _run(
        tmp_path, '[[faults]]\ncar = "L"\nkind = "pause"\nat_s = 20.0\nuntil_s = 23.0\n', 36.0)
    assert [r["action"] for r in rows] == ["stop", "cont"]
    L = tel["L"]
    tl = L["t_s"]
    assert not np.any((tl >= 20.0) & (tl < 23.0))  # frozen: no rows
    i = int(np.searchsorted(tl, 23.0))
    # the plant kept moving under the held input: 3 s at ~2 m/s, still on the circle r = 4
    moved = float(np.hypot(L["x_m"][i] - L["x_m"][i - 1], L["y_m"][i] - L["y_m"][i - 1]))
    assert 5.0 < moved < 6.5 and abs(float(np.hypot(L["x_m"][i], L["y_m"][i])) - 4.0) < 0.05
    t, e = _local_error(tel, "F1", "L")
    F = tel["F1"]
    i_det = int(np.nonzero((t >= 20.0) & (F["mode"] != 0))[0][0])
    i_res = i_det + int(np.nonzero(F["mode"][i_det:] == 0)[0][0])
    assert 20.45 < t[i_det] < 20.7  # noticed through the stale policy (after T), not at once
    assert float(F["v_mps"].min()) >= 0.0
    assert float(np.max(F["v_mps"][i_det:i_res])) <= float(F["v_mps"][i_det])
    t_1mm = _time_to_1mm(t, e, 23.0)
    print(f"\nleader paused 3 s in one process: time to 1 mm {t_1mm} s")
    assert t_1mm is not None and 0.0 < t_1mm <= 10.0


@pytest.mark.slow
def test_follower_restarted_in_one_process_rejoins(tmp_path):
    out, rows, tel = _run(
        tmp_path, '[[faults]]\ncar = "F1"\nkind = "restart"\nat_s = 20.0\nuntil_s = 23.0\n',
        40.0, chain=True)
    assert [r["action"] for r in rows] == ["kill", "restart"]
    F = tel["F1"]
    t = F["t_s"]
    assert not np.any((t >= 20.0) & (t < 23.0))
    i = int(np.searchsorted(t, 23.0))
    # the new computer starts where the old one died, standing still
    assert abs(t[i] - 23.0) < 1e-9 and F["v_mps"][i] == 0.0
    # (the last row is the state at the start of the last tick, 1 ms before the kill)
    jump = np.hypot(F["x_m"][i] - F["x_m"][i - 1], F["y_m"][i] - F["y_m"][i - 1])
    assert abs(jump - F["v_mps"][i - 1] * 1e-3) < 1e-5
    # no reversal (F2 from the fault on: the 3-car chain's start-up transient is not at issue)
    v2 = tel["F2"]["v_mps"][tel["F2"]["t_s"] >= 19.0]
    assert float(F["v_mps"].min()) >= 0.0 and float(v2.min()) >= 0.0
    t1, e1 = _local_error(tel, "F1", "L")
    t_1mm = _time_to_1mm(t1, e1, 23.0)
    # F2 follows the restarted car: at rest from the kill on, accepts the new incarnation
    t2, e2 = _local_error(tel, "F2", "F1")
    m2 = tel["F2"]["mode"]
    j = int(np.searchsorted(t2, 20.0))
    assert np.all(m2[j:int(np.searchsorted(t2, 23.0))] == 2)
    t2_1mm = _time_to_1mm(t2, e2, 23.0)
    metrics = json.loads((out / "metrics.json").read_text())
    print(f"\nF1 restarted 20 -> 23 s in one process: F1 time to 1 mm {t_1mm} s, "
          f"F2 {t2_1mm} s; F2 history {metrics['cars']['F2'].get('history_outcomes')}")
    assert t_1mm is not None and 0.0 < t_1mm <= 12.0
    assert t2_1mm is not None and t2_1mm <= 14.0
    assert float(e2[-1]) < 1e-3 and float(e1[-1]) < 1e-3


def test_leader_paused_10s_in_one_process_resyncs_and_every_car_recovers(tmp_path):
    # Frozen 10 s on the circle: the body drove on under the held input and ends metres off
    # p*. Re-engaging on estimates stale by 10 s reversed the leader at -9 m/s and diverged it;
    # the resync re-engages from the car's odometry through the catch-up.
    out, rows, tel = _run(tmp_path, '[[faults]]\ncar = "L"\nkind = "pause"\nat_s = 24.0\n'
                          'until_s = 34.0\n', 50.0)
    m = json.loads((out / "metrics.json").read_text())
    L = tel["L"]
    i = int(np.searchsorted(L["t_s"], 34.0))
    e_l = np.hypot(L["x_m"] - L["ref_x_m"], L["y_m"] - L["ref_y_m"])
    assert e_l[i] > 1.0  # it really came back far from its reference ...
    assert not m["cars"]["L"]["diverged"] and not m["cars"]["F1"]["diverged"]
    assert float(L["v_mps"].min()) >= 0.0 and float(tel["F1"]["v_mps"].min()) >= 0.0
    after = L["t_s"] >= 34.0  # ... and is back within 1 mm of p* within 10 s
    late = L["t_s"][after][np.nonzero(e_l[after] >= 1e-3)[0][-1]]
    t, e = _local_error(tel, "F1", "L")
    t_1mm = _time_to_1mm(t, e, 34.0)
    print(f"\nleader paused 10 s in one process: L within 1 mm {late - 34.0:.2f} s after, F1 "
          f"{t_1mm} s")
    assert late - 34.0 <= 10.0 and t_1mm is not None and t_1mm <= 10.0
    assert m["recovery"] == {"ok": True, "not_recovered": {}}


@pytest.mark.slow
def test_follower_paused_10s_in_one_process_is_judged_and_recovers(tmp_path):
    out, rows, tel = _run(tmp_path, '[[faults]]\ncar = "F1"\nkind = "pause"\nat_s = 24.0\n'
                          'until_s = 34.0\n', 50.0, chain=True)
    m = json.loads((out / "metrics.json").read_text())
    (r1,) = m["cars"]["F1"]["recoveries"]  # its own outage is an event (its samples waited)
    assert abs(r1["lost_s"] - 24.0) < 2e-3 and abs(r1["returned_s"] - 34.0) < 2e-3
    for car, pred in (("F1", "L"), ("F2", "F1")):
        t, e = _local_error(tel, car, pred)
        t_1mm = _time_to_1mm(t, e, 34.0)
        assert t_1mm is not None and t_1mm <= 10.0, car
        v = tel[car]["v_mps"][tel[car]["t_s"] >= 10.0]
        assert float(v.min()) >= 0.0, car
    assert m["recovery"]["ok"]
