"""[[faults]] (formation/scenario/faults.py): validation, partitions in one process, and real
processes killed and paused by the launcher (slow, integration)."""

from __future__ import annotations

import csv
import json
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from formation.launch.inprocess import run_inprocess
from formation.rundir.directory import read_table
from formation.scenario.document import ScenarioError
from formation.scenario.document import parse_scenario as _parse
from formation.scenario.faults import with_partitions
from tests.helpers.e2e import ROOT, launch, stop_all, wait_for

PAPER = (ROOT / "scenarios" / "paper.toml").read_text(encoding="utf-8")


def parse_scenario(text: str, source: str):
    return _parse(tomllib.loads(text), source)


def with_faults(text: str, duration_s: float | None = None) -> str:
    out = PAPER
    if duration_s is not None:
        out = out.replace("duration_s = 40.0", f"duration_s = {duration_s}")
    return out + "\n" + text


def test_fault_table_is_validated_with_field_names():
    bad = with_faults('[[faults]]\ncar = "L"\nkind = "pause"\nat_s = 5.0\n'
                      '[[faults]]\ncar = "Lx"\nkind = "kill"\nat_s = 5.0\n')
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(bad, "bad.toml")
    assert "faults[0].until_s: required for kind = 'pause'" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_faults('[[faults]]\ncar = "Lx"\nkind = "kill"\nat_s = 5.0\n'),
                       "bad.toml")
    assert "faults[0].car: no car has id 'Lx' (did you mean 'L'?)" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_faults('[[faults]]\ncar = "L"\nkind = "kill"\nat_s = 5.0\n'
                                   'until_s = 6.0\n'), "bad.toml")
    assert "faults[0].until_s: a kill has no end" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_faults('[[faults]]\ncar = "L"\nkind = "pause"\nat_s = 5.0\n'
                                   'until_s = 9.0\n[[faults]]\ncar = "L"\nkind = "kill"\n'
                                   'at_s = 8.0\n'), "bad.toml")
    assert "faults[1].at_s: overlaps faults[0]" in str(exc.value)


def test_partition_becomes_outages_on_every_link_of_the_car():
    text = with_faults('[[faults]]\ncar = "L"\nkind = "partition"\nat_s = 25.0\n'
                       'until_s = 28.0\n')
    scn = parse_scenario(text, "p.toml")
    imp = scn.link_impairments()[("L", "F1")]
    assert tuple(map(tuple, imp.outages)) == ((25.0, 28.0),)
    # the follower's partition hits the same link (from its receiving side)
    scn2 = parse_scenario(text.replace('car = "L"\nkind = "partition"',
                                       'car = "F1"\nkind = "partition"'), "p.toml")
    assert tuple(map(tuple, scn2.link_impairments()[("L", "F1")].outages)) == ((25.0, 28.0),)
    assert with_partitions({}, scn.faults) == {}


def test_partition_of_the_leader_in_one_process(tmp_path):
    text = with_faults('[[faults]]\ncar = "L"\nkind = "partition"\nat_s = 25.0\n'
                       'until_s = 28.0\n', duration_s=38.0)
    scn = parse_scenario(text, "partition.toml")
    out = run_inprocess(scn, tmp_path / "run", plots=False)
    metrics = json.loads((out / "metrics.json").read_text())
    (r,) = metrics["cars"]["F1"]["recoveries"]
    print(f"\npartition 3 s in one process: {r}")
    assert abs(r["lost_s"] - 24.99) < 1e-9 and abs(r["returned_s"] - 28.0) < 1e-9
    assert r["time_to_1mm_s"] is not None and r["time_to_1mm_s"] <= 10.0
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    assert [(x["car"], x["action"], float(x["t_applied_s"])) for x in rows] == [
        ("L", "partition", 25.0), ("L", "heal", 28.0)]
    tel = read_table(out / "cars" / "F1.parquet")
    assert float(np.min(tel["v_mps"])) >= 0.0


def _distributed(tmp_path: Path, fault: str, duration_s: float) -> tuple[int, Path, str]:
    path = tmp_path / "scenario.toml"
    path.write_text(with_faults(fault, duration_s), encoding="utf-8")
    out = tmp_path / "run"
    run = launch(path, out)
    try:
        rc = run.proc.wait(timeout=duration_s + 240.0)
    finally:
        stop_all(run)
    return rc, out, run.stdout() + run.stderr()


@pytest.mark.slow
@pytest.mark.integration
def test_leader_killed_distributed_follower_comes_to_rest(tmp_path):
    rc, out, text = _distributed(
        tmp_path, '[[faults]]\ncar = "L"\nkind = "kill"\nat_s = 20.0\n', duration_s=30.0)
    assert rc == 0, text[-3000:]
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    (kill,) = [x for x in rows if x["action"] == "kill"]
    t_kill = float(kill["t_applied_s"])
    assert abs(t_kill - 20.0) < 0.2 and kill["pid"]
    metrics = json.loads((out / "metrics.json").read_text())
    f1 = metrics["cars"]["F1"]
    (r,) = f1["recoveries"]
    tel = read_table(out / "cars" / "F1.parquet")
    t, mode, v = tel["t_s"], tel["mode"], tel["v_mps"]
    # Ground truth: the kill time of faults.csv; the first tick after it not tracking, from the
    # telemetry (the follower still had 0.5 s of valid delayed reference: only the liveliness
    # token can tell it this early), and the log line that says when it noticed.
    i_det = int(np.nonzero((t >= t_kill) & (mode != 0))[0][0])
    print(f"\nleader killed at {t_kill:.4f} s: detected at {t[i_det]:.4f} s "
          f"(+{1e3 * (t[i_det] - t_kill):.1f} ms), {r}, final speed {f1['final_speed_mps']}")
    assert 0.0 <= t[i_det] - t_kill <= 0.1
    assert mode[i_det] == 2  # rest at once, no coast until the stale timeout
    assert r["returned_s"] is None and r["detected_s"] == pytest.approx(t[i_det])
    log_text = (out / "log" / "car-F1.log").read_text(encoding="utf-8")
    assert "predecessor L lost (token gone)" in log_text
    assert float(np.min(v)) >= 0.0  # no reversal
    assert float(np.max(v[i_det:])) <= float(v[i_det])  # never faster than when it noticed
    assert f1["final_speed_mps"] <= 0.05


T_DELAY = 0.5  # the paper scenario's delay T, s


def _ground_truth_recovery(out: Path, t_lost: float) -> dict[str, float]:
    """One loss of L -> F1 judged from ground truth only: the link table (samples delivered),
    both cars' true states (telemetry) and F1's mode column; no metrics.json figure is used.

    Returns the return time (first sample delivered after the gap), the detection tick, the
    speed there, the largest speed from there to the resume, the smallest speed of the run and
    the time from the return until |p_F1(t) - p_L(t - T)| stays below 1 mm.
    """
    link = read_table(out / "links" / "L__F1.parquet")
    src = np.sort(np.asarray(link["t_source_s"])[np.asarray(link["dropped"]) == 0])
    t_back = float(src[src > t_lost + 0.5][0])
    F, L = read_table(out / "cars" / "F1.parquet"), read_table(out / "cars" / "L.parquet")
    t, v, mode = F["t_s"], F["v_mps"], F["mode"]
    e = np.hypot(F["x_m"] - np.interp(t - T_DELAY, L["t_s"], L["x_m"]),
                 F["y_m"] - np.interp(t - T_DELAY, L["t_s"], L["y_m"]))
    i_det = int(np.nonzero((t >= t_lost) & (mode != 0))[0][0])
    i_res = i_det + int(np.nonzero(mode[i_det:] == 0)[0][0])
    # the window of this event ends 10 s after the return (the next fault comes later)
    win = (t >= t_back) & (t <= t_back + 10.5)
    above = np.nonzero(win & (e >= 1e-3))[0]
    t_1mm = float(t[above[-1] + 1] - t_back) if above.size else 0.0
    return {"t_back": t_back, "t_det": float(t[i_det]), "v_det": float(v[i_det]),
            "v_stop_max": float(np.max(v[i_det:i_res])), "v_min": float(np.min(v)),
            "t_1mm": t_1mm, "e_end": float(e[np.nonzero(win)[0][-1]])}


def _assert_safe_recovery(g: dict[str, float]) -> None:
    assert g["v_min"] >= 0.0  # no reversal
    assert g["v_stop_max"] <= g["v_det"]  # never faster in the stop than when it noticed
    assert 0.0 < g["t_1mm"] <= 10.0 and g["e_end"] < 1e-3


@pytest.mark.slow
@pytest.mark.integration
def test_outages_1_3_10s_distributed(tmp_path):
    # One distributed run, three outages of the link L -> F1 at the paper's speed (on the
    # circle), each followed by more than 10 s of tracking.
    windows = [(20.0, 21.0), (32.0, 35.0), (46.0, 56.0)]
    text = "[[links]]\nfrom = \"L\"\nto = \"F1\"\n[links.impairment]\noutages = [" + ", ".join(
        f"[{a}, {b}]" for a, b in windows) + "]\n"
    rc, out, log_text = _distributed(tmp_path, text, duration_s=67.0)
    assert rc == 0, log_text[-3000:]
    for a, b in windows:
        g = _ground_truth_recovery(out, a - 0.05)
        print(f"\noutage {b - a:.0f} s distributed: {g}")
        assert abs(g["t_back"] - b) < 0.05  # the impairment's window, applied on the source time
        _assert_safe_recovery(g)


@pytest.mark.slow
@pytest.mark.integration
def test_leader_paused_3s_distributed(tmp_path):
    rc, out, text = _distributed(
        tmp_path, '[[faults]]\ncar = "L"\nkind = "pause"\nat_s = 20.0\nuntil_s = 23.0\n',
        duration_s=36.0)
    assert rc == 0, text[-3000:]
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    assert [x["action"] for x in rows] == ["stop", "cont"]
    t_stop, t_cont = (float(x["t_applied_s"]) for x in rows)
    g = _ground_truth_recovery(out, t_stop - 0.05)
    print(f"\nleader paused 3 s distributed: {g}")
    assert t_cont <= g["t_back"] < t_cont + 0.5  # samples resume once the leader runs again
    _assert_safe_recovery(g)


F2_CAR = '\n[[cars]]\nid = "F2"\nrole = "follower"\nfollows = "F1"\ndelay_s = 0.5\n'


def _pauses(car: str, windows: list[tuple[float, float]]) -> str:
    return "".join(f'[[faults]]\ncar = "{car}"\nkind = "pause"\nat_s = {a}\nuntil_s = {b}\n'
                   for a, b in windows)


def _assert_no_self_stop(out: Path) -> None:
    """No process took its own frozen link for a dead launcher."""
    for log_file in (out / "log").glob("*.log"):
        text = log_file.read_text(encoding="utf-8", errors="replace")
        assert "the launcher is" not in text, f"{log_file.name}: {text[-2000:]}"


def _time_to_1mm(out: Path, pred: str, car: str, t_back: float, t_until: float) -> float:
    """From t_back until |p_car(t) - p_pred(t - T)| stays under 1 mm up to t_until, s, from the
    true states in both cars' telemetry (no metrics.json figure)."""
    P, C = read_table(out / "cars" / f"{pred}.parquet"), read_table(out / "cars" / f"{car}.parquet")
    t = C["t_s"]
    e = np.hypot(C["x_m"] - np.interp(t - T_DELAY, P["t_s"], P["x_m"]),
                 C["y_m"] - np.interp(t - T_DELAY, P["t_s"], P["y_m"]))
    win = (t >= t_back) & (t <= t_until)
    above = np.nonzero(win & (e >= 1e-3))[0]
    assert e[np.nonzero(win)[0][-1]] < 1e-3, f"{car}: not within 1 mm by t = {t_until} s"
    return float(t[above[-1] + 1] - t_back) if above.size else 0.0


@pytest.mark.slow
@pytest.mark.integration
def test_leader_paused_1s_then_10s_distributed(tmp_path):
    # Frozen for longer than the 1 s lease both times: every link of the leader closes.
    windows = [(10.0, 11.0), (24.0, 34.0)]
    rc, out, text = _distributed(tmp_path, _pauses("L", windows), duration_s=50.0)
    assert rc == 0, text[-3000:]
    _assert_no_self_stop(out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["recovery"]["ok"] and metrics["run"]["missing_chunks"] == {}
    for a, b in windows:
        g = _ground_truth_recovery(out, a - 0.05)
        print(f"\nleader paused {b - a:.0f} s distributed: {g}")
        assert b <= g["t_back"] < b + 0.5  # its samples resume once it runs again
        assert g["v_min"] >= 0.0 and 0.0 < g["t_1mm"] <= 10.0
    assert all(r["time_to_1mm_s"] is not None for r in metrics["cars"]["L"]["recoveries"])
    assert metrics["cars"]["L"]["t_end_s"] > 49.9  # the leader ran to the end


@pytest.mark.slow
@pytest.mark.integration
def test_follower_paused_3s_then_10s_distributed(tmp_path):
    # L -> F1 -> F2 with F1 frozen twice: F1 rejoins L, F2 rejoins F1.
    windows = [(10.0, 13.0), (24.0, 34.0)]
    rc, out, text = _distributed(tmp_path, F2_CAR + _pauses("F1", windows), duration_s=50.0)
    assert rc == 0, text[-3000:]
    _assert_no_self_stop(out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["recovery"]["ok"] and metrics["run"]["missing_chunks"] == {}
    for car in ("L", "F1", "F2"):
        assert metrics["cars"][car]["t_end_s"] > 49.9, car
    for (a, b), until in zip(windows, [windows[1][0], 50.0], strict=True):
        t1 = _time_to_1mm(out, "L", "F1", b, until)
        t2 = _time_to_1mm(out, "F1", "F2", b, until)
        print(f"\nF1 paused {b - a:.0f} s: F1 within 1 mm of L after {t1:.2f} s, F2 of F1 "
              f"after {t2:.2f} s")
        assert t1 <= 10.0 and t2 <= 10.0
    for car in ("F1", "F2"):  # no reversal from the faults on (F2's start-up is not at issue)
        tel = read_table(out / "cars" / f"{car}.parquet")
        assert float(np.min(tel["v_mps"][tel["t_s"] >= 9.0])) >= -1e-12, car
        for r in metrics["cars"][car]["recoveries"]:
            assert r["time_to_1mm_s"] is not None and r["time_to_1mm_s"] <= 12.0, (car, r)


@pytest.mark.slow
@pytest.mark.integration
def test_follower_restarted_distributed_rejoins(tmp_path):
    # L -> F1 -> F2; F1's process killed at 20 s and started again at 23 s (the launcher).
    rc, out, text = _distributed(
        tmp_path, F2_CAR + '[[faults]]\ncar = "F1"\nkind = "restart"\nat_s = 20.0\n'
        'until_s = 23.0\n', duration_s=40.0)
    assert rc == 0, text[-3000:]
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    assert [x["action"] for x in rows] == ["kill", "restart"] and rows[1]["pid"]
    t_kill, t_spawn = (float(x["t_applied_s"]) for x in rows)
    F1, L, F2 = (read_table(out / "cars" / f"{c}.parquet") for c in ("F1", "L", "F2"))
    t = F1["t_s"]
    i = int(np.nonzero(t > t_kill)[0][0])  # the restarted process's first row
    t_restart = float(t[i])
    assert t_spawn <= t_restart < t_spawn + 10.0 and F1["v_mps"][i] == 0.0
    # It stands where the old process died: the last row that reached the recorder, moved on
    # at its speed until the kill of faults.csv (chunks of the last 0.1-0.2 s are lost with it)
    gap = np.hypot(F1["x_m"][i] - F1["x_m"][i - 1], F1["y_m"][i] - F1["y_m"][i - 1])
    assert abs(gap - F1["v_mps"][i - 1] * (t_kill - t[i - 1])) < 0.01
    e1 = np.hypot(F1["x_m"] - np.interp(t - T_DELAY, L["t_s"], L["x_m"]),
                  F1["y_m"] - np.interp(t - T_DELAY, L["t_s"], L["y_m"]))
    above = np.nonzero((t >= t_restart) & (e1 >= 1e-3))[0]
    t1_1mm = float(t[above[-1] + 1] - t_restart)
    t2 = F2["t_s"]
    e2 = np.hypot(F2["x_m"] - np.interp(t2 - T_DELAY, t, F1["x_m"]),
                  F2["y_m"] - np.interp(t2 - T_DELAY, t, F1["y_m"]))
    j = int(np.nonzero((t2 >= t_kill) & (F2["mode"] == 2))[0][0])
    link = read_table(out / "links" / "F1__F2.parquet")
    src = np.asarray(link["t_source_s"])[np.asarray(link["dropped"]) == 0]
    print(f"\nF1 restarted: killed {t_kill:.3f}, started {t_spawn:.3f}, first tick {t_restart:.3f}"
          f" s; F1 time to 1 mm {t1_1mm:.2f} s; F2 rests at {t2[j]:.3f} s; F2 final error "
          f"{e2[-1]:.2e} m")
    assert 0.0 < t1_1mm <= 12.0 and e1[-1] < 1e-3
    assert t2[j] - t_kill <= 0.1  # F2 noticed F1's token vanish
    assert np.any(src >= t_restart)  # the new incarnation's samples reached F2 ...
    assert e2[-1] < 1e-3  # ... and F2 tracks it again
    # no reversal; round-off allowed: resuming from exactly 0 m/s, one run gave a = -5e-16
    # m/s^2 at the first catch-up tick (a_vec = 0 up to round-off there), v = -5e-19 m/s
    assert float(F1["v_mps"].min()) >= -1e-12 and float(F2["v_mps"][t2 >= 19.0].min()) >= 0.0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start_router(port: int, log_path: Path):
    import subprocess

    from tests.helpers.e2e import PYTHON

    proc = subprocess.Popen(
        [str(PYTHON), "-m", "formation", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        cwd=ROOT, stdin=subprocess.DEVNULL, stdout=open(log_path, "ab"),  # noqa: SIM115
        stderr=subprocess.STDOUT, start_new_session=True)
    wait_for(lambda: "tcp/127.0.0.1" in log_path.read_text(errors="replace"), 30.0,
             "the router to listen")
    return proc


@pytest.mark.slow
@pytest.mark.integration
def test_router_restart_in_client_mode_cars_rest_and_resume(tmp_path, monkeypatch):
    # Every process a client of a `formation router` process; the router is killed (SIGKILL)
    # at t ~ 12 s of the run and started again on the same port 3 s later.
    import os
    import signal
    import time

    port = _free_port()
    router_log = tmp_path / "router.log"
    router = _start_router(port, router_log)
    monkeypatch.setenv("FORMATION_ZENOH_CONNECT", f"tcp/127.0.0.1:{port}")
    monkeypatch.setenv("FORMATION_ZENOH_MODE", "client")
    path = tmp_path / "scenario.toml"
    path.write_text(with_faults("", 32.0), encoding="utf-8")
    out = tmp_path / "run"
    run = launch(path, out)
    try:
        wait_for(lambda: any(float(m) >= 12.0 for m in
                             re.findall(r"t = +([0-9.]+) s", run.stdout())), 120.0, "t = 12 s")
        t_kill = time.time()
        os.killpg(router.pid, signal.SIGKILL)
        router.wait(10)
        time.sleep(3.0)
        t_back = time.time()
        router = _start_router(port, router_log)
        rc = run.proc.wait(timeout=150.0)
    finally:
        stop_all(run)
        os.killpg(router.pid, signal.SIGKILL)
        router.wait(10)
    metrics = json.loads((out / "metrics.json").read_text())
    epoch = float(metrics["run"]["epoch_unix_s"])
    t_kill, t_back = t_kill - epoch, t_back - epoch
    F, L = read_table(out / "cars" / "F1.parquet"), read_table(out / "cars" / "L.parquet")
    t, mode, v = F["t_s"], F["mode"], F["v_mps"]
    e = np.hypot(F["x_m"] - np.interp(t - T_DELAY, L["t_s"], L["x_m"]),
                 F["y_m"] - np.interp(t - T_DELAY, L["t_s"], L["y_m"]))
    log_text = (out / "log" / "car-F1.log").read_text(encoding="utf-8")
    rested = (t > t_kill) & (t < t_back + 0.5) & (mode == 2)
    resumed = np.nonzero((t > t_back) & (mode == 0))[0]
    print(f"\nrouter killed at t = {t_kill:.2f} s, back at {t_back:.2f} s: exit {rc}, F1 rows "
          f"at rest {int(rested.sum())}, resumed at {t[resumed[0]] if resumed.size else None}"
          f", final error {e[-1]:.2e} m, missing chunks {metrics['run']['missing_chunks']}")
    assert rc == 0 and metrics["run"]["missing_chunks"] == {}  # rows held, sent after
    assert "predecessor L lost (token gone)" in log_text  # it noticed
    i_det = int(np.nonzero((t > t_kill - 0.05) & (mode != 0))[0][0])
    assert t[i_det] - t_kill < 0.2 and mode[i_det] == 2  # ... at once, resting
    assert rested.sum() > 0  # ... and rested while the router was away
    assert resumed.size and e[-1] < 1e-3  # ... and tracks again once it is back
    assert float(v.min()) >= 0.0
    assert metrics["cars"]["F1"]["t_end_s"] > 31.0 and metrics["cars"]["L"]["t_end_s"] > 31.0


@pytest.mark.slow
@pytest.mark.integration
def test_recorder_frozen_mid_run_loses_no_telemetry(tmp_path):
    # The recorder stopped (SIGSTOP) for 3 s: longer than its 1 s lease, so its links close and
    # the chunks put meanwhile never reach it. The cars hold every chunk until the recorder's
    # receipt names it (formation/process/delivery.py) and put the missing ones again.
    import os
    import signal
    import time

    path = tmp_path / "scenario.toml"
    path.write_text(with_faults("", 20.0), encoding="utf-8")
    out = tmp_path / "run"
    run = launch(path, out)
    try:
        wait_for(lambda: any(float(m) >= 8.0 for m in
                             re.findall(r"t = +([0-9.]+) s", run.stdout())), 120.0, "t = 8 s")
        pid = run.pids()["recorder"]
        os.kill(pid, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(pid, signal.SIGCONT)
        rc = run.proc.wait(timeout=120.0)
    finally:
        stop_all(run)
    metrics = json.loads((out / "metrics.json").read_text())
    info = metrics["run"]
    resent = {c: r["runtime"]["delivery_resent"] for c, r in info["final_reports"].items()}
    print(f"\nrecorder frozen 3 s: exit {rc}, chunks resent {resent}, missing "
          f"{info['missing_chunks']}")
    assert rc == 0, run.stdout()[-2000:] + run.stderr()[-2000:]
    assert info["missing_chunks"] == {}
    assert sum(resent.values()) > 0  # chunks were lost with the links and put again
    _assert_no_self_stop(out)
    for car in ("L", "F1"):
        t = read_table(out / "cars" / f"{car}.parquet")["t_s"]
        assert t.size == 20_000 and np.all(np.diff(t) > 0), car  # every tick, once
