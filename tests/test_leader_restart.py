"""Restart of the leader (``[[faults]] kind = "restart"``, car L), in one process and with real
processes (slow): the new computer starts the car where the old one died, at speed 0, and brings
it back onto its own reference p*(t) through the catch-up (agents/leader.py ``start_at_rest``);
its follower rests on the vanished token and reacquires the new incarnation.

Judged from ground truth: faults.csv, the true states of the telemetry, p*(t) evaluated here
from the scenario's reference, the local errors recomputed from both cars' true positions.
Bounds: the issue's (time to 1 mm <= 10 s, no reversal, final errors < 1 mm) and, for the
leader's transient, |p_L''| <= max |p*''| + ``catchup_accel_mps2``: the shifted reference's
acceleration is p*'' + D'' with |D''| bounded by that option (agents/outage.py).
"""

from __future__ import annotations

import csv
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from agents.outage import CatchUp, start_accel
from agents.references import make_reference
from formation.launch.inprocess import run_inprocess
from formation.rundir.directory import read_table
from formation.scenario.document import parse_scenario
from tests.helpers.e2e import ROOT, launch, stop_all

PAPER = (ROOT / "scenarios" / "paper.toml").read_text(encoding="utf-8")
F2 = '\n[[cars]]\nid = "F2"\nrole = "follower"\nfollows = "F1"\ndelay_s = 0.5\n'
RESTART = '\n[[faults]]\ncar = "L"\nkind = "restart"\nat_s = 20.0\nuntil_s = 23.0\n'
T = 0.5
BOUND = 2.0  # follower.catchup_accel_mps2, the default (agents/config.py)


def _scenario_text(duration_s: float) -> str:
    return PAPER.replace("duration_s = 40.0", f"duration_s = {duration_s}") + F2 + RESTART


def _time_to_1mm(t: np.ndarray, e: np.ndarray, t_back: float) -> float | None:
    above = np.nonzero((t >= t_back) & (e >= 1e-3))[0]
    if above.size == 0:
        return 0.0
    return None if above[-1] + 1 >= t.size else float(t[above[-1] + 1] - t_back)


def _local(tel, car: str, pred: str) -> tuple[np.ndarray, np.ndarray]:
    F, P = tel[car], tel[pred]
    t = F["t_s"]
    return t, np.hypot(F["x_m"] - np.interp(t - T, P["t_s"], P["x_m"]),
                       F["y_m"] - np.interp(t - T, P["t_s"], P["y_m"]))


def _check(text: str, out: Path, t_kill: float, t_spawn: float) -> dict[str, float]:
    """The assertions common to both modes; the figures for the note."""
    scn = parse_scenario(tomllib.loads(text), "restart.toml")
    ref = make_reference(scn.to_sim_config().reference)
    tel = {c: read_table(out / "cars" / f"{c}.parquet") for c in scn.car_ids}
    L = tel["L"]
    t = L["t_s"]
    i = int(np.nonzero(t > t_kill)[0][0])  # the new computer's first row
    t_back = float(t[i])
    assert t_spawn - 1e-9 <= t_back < t_spawn + 10.0
    assert L["v_mps"][i] == 0.0  # standing still ...
    gap = np.hypot(L["x_m"][i] - L["x_m"][i - 1], L["y_m"][i] - L["y_m"][i - 1])
    assert abs(gap - L["v_mps"][i - 1] * (t_kill - t[i - 1])) < 0.01  # ... where it died
    P = np.array([ref.evaluate(float(x)).p for x in t])
    e_l = np.hypot(L["x_m"] - P[:, 0], L["y_m"] - P[:, 1])
    assert e_l[i] > 1.0  # p* moved on while the computer was down (the test means something)
    after = t >= t_back
    v, a, w = L["v_mps"][after], L["a_mps2"][after], L["w_radps"][after]
    assert float(v.min()) >= 0.0  # no reversal
    acc = np.array([np.hypot(*ref.evaluate(float(x)).ddp) for x in t[after][::10]])
    assert float(np.max(np.hypot(a, v * w))) <= float(acc.max()) + BOUND
    l_1mm = _time_to_1mm(t, e_l, t_back)
    assert l_1mm is not None and l_1mm <= 10.0 and float(e_l[-1]) < 1e-3
    metrics = json.loads((out / "metrics.json").read_text())
    (rec,) = metrics["cars"]["L"]["recoveries"]
    assert rec["lost_s"] == pytest.approx(float(t[i - 1]))
    assert rec["returned_s"] == rec["resumed_s"] == pytest.approx(t_back)
    assert abs(rec["time_to_1mm_s"] - l_1mm) < 2e-3
    # F1 rests from the kill (the token: at once; distributed within 100 ms) until the new
    # incarnation's samples are fresh, then reacquires; F2 keeps following F1
    F1 = tel["F1"]
    t1, e1 = _local(tel, "F1", "L")
    j = int(np.nonzero((t1 >= t_kill) & (F1["mode"] == 2))[0][0])
    assert t1[j] - t_kill <= 0.1
    k = int(np.nonzero((t1 > t1[j]) & (F1["mode"] == 0))[0][0])
    assert t1[k] >= t_back + T - 0.01 and np.all(F1["mode"][j:k] == 2)
    f1_1mm = _time_to_1mm(t1, e1, t_back)
    t2, e2 = _local(tel, "F2", "F1")
    f2_1mm = _time_to_1mm(t2, e2, t_back)
    assert f1_1mm is not None and f1_1mm <= 10.0 and float(e1[-1]) < 1e-3
    assert f2_1mm is not None and f2_1mm <= 10.0 and float(e2[-1]) < 1e-3
    for c in ("F1", "F2"):  # no reversal (from 19 s: the chain's start-up is not at issue)
        assert float(tel[c]["v_mps"][tel[c]["t_s"] >= 19.0].min()) >= 0.0
    return {"t_back": t_back, "L": l_1mm, "F1": f1_1mm, "F2": f2_1mm,
            "F1_rest_after_kill_s": float(t1[j] - t_kill)}


def test_catchup_from_rest_starts_forward_and_respects_the_bound():
    # The paper's circle 3 s after the car died on it: heading 1.5 rad behind p*', p*'' pointing
    # backwards relative to the car (the case that reversed the car without D''(t0)).
    th = 0.3
    ref_acc = np.array([-np.cos(th + 1.5), -np.sin(th + 1.5)]) * 1.0  # centripetal, 1 m/s^2
    d0, dd0 = np.array([-4.0, -3.0]), -2.0 * np.array([np.cos(th + 1.5), np.sin(th + 1.5)])
    a0 = start_accel(th, ref_acc, BOUND)
    cu = CatchUp.plan(10.0, d0, dd0, BOUND, a0)
    start = ref_acc + np.array(cu.accel(10.0))  # r_c''(t0): forward along the heading
    heading = np.array([np.cos(th), np.sin(th)])
    cross = float(heading[0] * start[1] - heading[1] * start[0])
    assert float(start @ heading) > 0.0 and abs(cross) < 1e-12
    ts = np.linspace(10.0, 10.0 + cu.duration_s, 4001)
    dd = np.array([cu.accel(x) for x in ts])
    assert float(np.max(np.hypot(dd[:, 0], dd[:, 1]))) <= BOUND * 1.01  # 65-point grid
    off = np.array([cu.offset(x) for x in ts])
    assert np.allclose(off[0], [*d0, *dd0]) and np.allclose(off[-1], 0.0, atol=1e-9)
    h = ts[1] - ts[0]  # accel is the derivative of the offset's rate (finite differences)
    fd = np.gradient(off[:, 2:], h, axis=0)
    assert np.allclose(fd[5:-5], dd[5:-5], atol=1e-3)
    plain = CatchUp.plan(10.0, d0, dd0, BOUND)  # a follower's catch-up is unchanged: D''(t0) 0
    assert plain.accel(10.0) == (0.0, 0.0)


def test_leader_restarted_in_one_process_rejoins(tmp_path):
    text = _scenario_text(40.0)
    out = run_inprocess(parse_scenario(tomllib.loads(text), "r.toml"), tmp_path / "run",
                        plots=False)
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    assert [(r["action"], float(r["t_applied_s"])) for r in rows] == [
        ("kill", 20.0), ("restart", 23.0)]
    L = read_table(out / "cars" / "L.parquet")
    assert not np.any((L["t_s"] >= 20.0) & (L["t_s"] < 23.0))
    fig = _check(text, out, 20.0, 23.0)
    assert fig["t_back"] == 23.0
    print(f"\nleader restarted 20 -> 23 s in one process: time to 1 mm L {fig['L']:.3f} s, "
          f"F1 {fig['F1']:.3f} s, F2 {fig['F2']:.3f} s (from 23 s)")


@pytest.mark.slow
@pytest.mark.integration
def test_leader_restarted_distributed_rejoins(tmp_path):
    text = _scenario_text(42.0)
    path = tmp_path / "scenario.toml"
    path.write_text(text, encoding="utf-8")
    out = tmp_path / "run"
    run = launch(path, out)
    try:
        rc = run.proc.wait(timeout=42.0 + 240.0)
    finally:
        stop_all(run)
    log = run.stdout() + run.stderr()
    assert rc == 0, log[-3000:]
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    assert [x["action"] for x in rows] == ["kill", "restart"] and rows[1]["pid"]
    t_kill, t_spawn = (float(x["t_applied_s"]) for x in rows)
    fig = _check(text, out, t_kill, t_spawn)
    print(f"\nleader restarted distributed: killed {t_kill:.3f}, started {t_spawn:.3f}, first "
          f"tick {fig['t_back']:.3f} s; time to 1 mm (from its first tick) L {fig['L']:.3f} s, "
          f"F1 {fig['F1']:.3f} s, F2 {fig['F2']:.3f} s; F1 rested "
          f"{1e3 * fig['F1_rest_after_kill_s']:.1f} ms after the kill")
