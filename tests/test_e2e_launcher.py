"""End to end: ``formation run`` starts real processes on the embedded Zenoh router and does its
job: the cars converge as in the one-process harness, the run directory is complete, and every
way a run can end (normal, Ctrl-C, SIGTERM, a crashed car, a killed launcher, a bad scenario)
leaves no process behind and a readable run directory.

Bounds against the harness (``agents.harness.simulate`` on the same scenario and duration, run
inside the test; same maths, simulated time, ideal 1 kHz loop):

- ``RMS_REL_TOL``: the RMS error over [eps, end] (time-weighted: a real loop's rows are not
  uniform) is dominated by the deterministic transient right after the clutch closes (identical
  initial states and laws), so the distributed value must stay below the harness value plus
  15 % per stage of the chain (the leader and a first follower 15 %, the k-th follower
  k x 15 %), and above half of it (a sanity bound: far better than the harness would mean a
  different law). Once, on a machine running three test suites at once, a start-up stall
  (the plant coasting with its input held) put F1 of jitter_loss at 0.81x: timing moves the
  transient either way, so only the upper bound is the claim.
  Each stage adds its own real-time perturbation (a first tick up to a few ms late, skipped
  deadlines) and follows the *distributed* path of its predecessor, which deviates from the
  harness path by more at every stage (chain3, measured: L 0.4 mm, F1 1 mm, F2 5 mm, F3 8 mm
  after t = 4 s) and is passed on amplified (|H(j w)| peaks above 1, equations.md "Chains").
  Measured on a loaded 2-core machine (loops at 650-970 Hz effective rate, stalls up to
  ~50 ms): L, F1 and F2 of paper, chain3 and jitter_loss 0.1-4 % apart, chain3's F3 3-18 %.
  A wrong law (no disturbance estimate, a wrong delay) changes these by factors.
- ``LATE_MARGIN_M``: over the last ``LATE_S`` seconds the harness has converged to 0.01-0.05
  mm; the real loop converges more slowly (skipped ticks hold the input longer; the
  sampled-data steady error grows with the square of the period, equations.md "Sampled
  data"): measured 0.02-0.12 mm at 10 s, and 1.0 mm vs 0.1 mm over [7 s, 8 s] of an 8 s run on
  a loop at 450-500 Hz with 85 ms stalls. The distributed late max must stay below the harness
  late max + 2 mm (twice the worst excess measured), still 25x below the post-clutch errors.
- ``SHRINK``: convergence, not merely boundedness: the late max must be below 10 % of the
  same run's max over [eps, eps + 1 s] (the harness shrinks it by more than 100x).
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from formation.analysis.metrics_file import load_metrics
from formation.analysis.metrics_model import Metrics
from formation.rundir.directory import read_table
from formation.scenario.document import load_scenario
from tests.helpers.e2e import (
    SCENARIOS,
    CarErrors,
    LaunchedRun,
    alive_children,
    fmt_mm,
    harness_errors,
    launch,
    pid_gone,
    proc_state,
    read_pids,
    run_errors,
    stop_all,
    wait_exit,
    wait_for,
    wait_running,
)

pytestmark = pytest.mark.integration

DURATION_S = 10.0  # shortened runs (the scenarios run 40 s)
LATE_S = 2.0  # the "converged" window [end - LATE_S, end], s
RMS_REL_TOL = 0.15
RMS_LOWER_SANITY = 0.5  # see _assert_converges
LATE_MARGIN_M = 2e-3
SHRINK = 0.1
INTERRUPT_AT_S = 3.0  # run time at which the interruption tests act, s
LONG_S = 60.0  # duration of the runs that are interrupted (they never end on their own)
START_TIMEOUT_S = 60.0  # startup (router, processes, Zenoh sessions) + pre-roll, busy machine
END_TIMEOUT_S = 90.0  # a normal run's end: duration + the recorder's metrics and figures
STOP_TIMEOUT_S = 30.0  # signal -> exit: cars (5 s grace) + metrics and figures (measured 2-4 s)
ORPHAN_TIMEOUT_S = 15.0  # launcher SIGKILLed -> its cars gone on their own
RECORDER_ORPHAN_TIMEOUT_S = 30.0  # ... the recorder, which still draws figures (measured 2-4 s)


# ---------------------------------------------------------------------------- checks
def _assert_all_gone(run: LaunchedRun) -> dict[str, int]:
    pids = run.pids()
    assert pids is not None, f"no readable {run.out}/log/processes.json"
    assert pids["launcher"] == run.pid
    left = alive_children(pids)
    assert not left, f"still running after the launcher exited: " \
        f"{ {n: (p, proc_state(p)) for n, p in left.items()} }"
    return pids


def _assert_readable(out: Path, cars: list[str]) -> Metrics:
    for cid in cars:
        table = read_table(out / "cars" / f"{cid}.parquet")
        assert table["t_s"].size > 0, f"{cid}: no telemetry rows"
        assert np.all(np.diff(table["t_s"]) > 0), f"{cid}: t_s not increasing"
        assert np.all(np.isfinite(table["x_m"])) and np.all(np.isfinite(table["y_m"]))
    metrics_path = out / "metrics.json"
    assert metrics_path.exists(), f"no metrics.json in {out}"
    metrics = load_metrics(metrics_path)
    assert set(metrics.cars) == set(cars)
    for cid in cars:  # the data up to the interruption made it into the metrics
        c = metrics.cars[cid]
        assert c.t_end_s >= INTERRUPT_AT_S, (cid, c.t_end_s)
        assert c.rms_error_m is not None and c.rms_error_m > 0, (cid, c)
    return metrics


def _assert_complete(out: Path, cars: list[str], links: list[tuple[str, str]]) -> None:
    for name in ("scenario.toml", "scenario.resolved.json", "metrics.json"):
        assert (out / name).is_file(), name
    for cid in cars:
        assert (out / "cars" / f"{cid}.parquet").is_file(), cid
        assert (out / "timing" / f"{cid}.parquet").is_file(), cid
        timing = read_table(out / "timing" / f"{cid}.parquet")
        assert timing["lateness_s"].size > 0
    for src, dst in links:
        assert (out / "links" / f"{src}__{dst}.parquet").is_file(), (src, dst)
    pngs = sorted((out / "figures").glob("*.png"))
    assert pngs, "no figures"
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", p


def _print_comparison(
    name: str, dist: dict[str, CarErrors], harness: dict[str, CarErrors], metrics: Metrics,
) -> None:
    print(f"\n[{name}] errors in mm: distributed vs harness")
    print(f"{'car':<5}{'rms[eps,end]':>22}{'max[eps,end]':>22}{'max post-clutch':>22}"
          f"{'max last ' + str(LATE_S) + ' s':>22}")
    for cid in dist:
        d, h = dist[cid], harness[cid]
        print(f"{cid:<5}"
              + "".join(f"{fmt_mm(a) + ' / ' + fmt_mm(b):>22}" for a, b in (
                  (d.rms_eps_m, h.rms_eps_m), (d.max_eps_m, h.max_eps_m),
                  (d.max_post_clutch_m, h.max_post_clutch_m), (d.max_late_m, h.max_late_m))))
    assert metrics.realtime is not None
    for cid in metrics.chain:
        rt = metrics.realtime.cars[cid]
        print(f"{cid}: lag p99 {1e3 * (rt.lag_p99_s or math.nan):.3f} ms, "
              f"late ticks {rt.late_ticks}, skipped {rt.skipped_ticks}, "
              f"tick period max {1e3 * (rt.tick_period_max_s or math.nan):.1f} ms")
    for lname, lk in metrics.links.items():
        print(f"{lname}: samples {lk.samples} lost {lk.lost} "
              f"latency p50 {1e3 * lk.latency_p50_s:.2f} ms p99 "
              f"{1e3 * lk.latency_p99_s:.2f} ms max {1e3 * lk.latency_max_s:.2f} ms, "
              f"bus p50 {1e3 * lk.bus_latency_p50_s:.2f} ms, "
              f"injected p50 {1e3 * lk.injected_delay_p50_s:.2f} ms")


def _assert_converges(cid: str, depth: int, d: CarErrors, h: CarErrors) -> None:
    assert all(math.isfinite(v) for v in (d.rms_eps_m, d.max_late_m, d.max_post_clutch_m)), d
    tol = RMS_REL_TOL * max(1, depth)
    # The claim is an upper bound: the distributed follower is no worse than the one-process
    # result plus a margin for real loop timing. A run far *better* than the harness would mean
    # it is not running the same law: the lower sanity bound. A stall at start-up on a loaded
    # machine (the plant coasting with the input held) legitimately shifts the transient by
    # 20 % either way; seen once at 0.81x on a machine running three test suites at once.
    assert d.rms_eps_m <= (1 + tol) * h.rms_eps_m, (
        f"{cid} (depth {depth}): rms over [eps, end] {d.rms_eps_m:.4g} m vs harness "
        f"{h.rms_eps_m:.4g} m, allowed {1 + tol:.2f}x")
    assert d.rms_eps_m >= RMS_LOWER_SANITY * h.rms_eps_m, (
        f"{cid} (depth {depth}): rms over [eps, end] {d.rms_eps_m:.4g} m is far below the "
        f"harness's {h.rms_eps_m:.4g} m: not the same control law?")
    assert d.max_late_m <= h.max_late_m + LATE_MARGIN_M, (
        f"{cid}: max over the last {LATE_S} s {d.max_late_m:.4g} m vs harness "
        f"{h.max_late_m:.4g} m + {LATE_MARGIN_M} m")
    assert d.max_late_m <= SHRINK * d.max_post_clutch_m, (
        f"{cid}: error did not shrink: late max {d.max_late_m:.4g} m, post-clutch max "
        f"{d.max_post_clutch_m:.4g} m")


def _run_to_end(tmp_path: Path, scenario: str) -> tuple[LaunchedRun, Metrics, float]:
    out = tmp_path / "run"
    run = launch(SCENARIOS / f"{scenario}.toml", out, "--duration", str(DURATION_S))
    t0 = time.monotonic()
    try:
        rc = wait_exit(run, END_TIMEOUT_S)
        wall = time.monotonic() - t0
        assert rc == 0, f"exit code {rc}\n{run.stdout()[-4000:]}\n{run.stderr()[-4000:]}"
        _assert_all_gone(run)
        metrics = load_metrics(out)
    finally:
        stop_all(run)
    assert metrics.run.mode == "distributed"
    # No data lost between the cars and the recorder: every announced chunk arrived, every
    # control tick has its telemetry row and its timing row.
    assert metrics.run.missing_chunks == {}, metrics.run.missing_chunks
    assert set(metrics.run.final_reports) == set(metrics.chain)
    for cid in metrics.chain:
        tel = read_table(out / "cars" / f"{cid}.parquet")
        timing = read_table(out / "timing" / f"{cid}.parquet")
        assert tel["t_s"].size == timing["tick"].size == metrics.cars[cid].rows, cid
        assert np.all(np.diff(timing["tick"]) >= 1), cid  # one row per tick, in order
    for cid in metrics.chain:
        c = metrics.cars[cid]
        # the run reached its (shortened) end and no further: the last tick's deadline is
        # duration - 1 ms, its sampling time that plus the tick's lateness
        assert DURATION_S - 0.05 <= c.t_end_s < DURATION_S + 0.5, (cid, c.t_end_s)
    assert "run directory:" in run.stdout()
    return run, metrics, wall


def _compare_with_harness(name: str, out: Path, metrics: Metrics) -> tuple[dict, dict]:
    end = min(metrics.cars[c].t_end_s for c in metrics.chain)
    harness, harness_links = harness_errors(SCENARIOS / f"{name}.toml", DURATION_S, LATE_S)
    dist = run_errors(out, end, LATE_S)
    _print_comparison(name, dist, harness, metrics)
    assert set(dist) == set(harness) == set(metrics.chain)
    scn = load_scenario(SCENARIOS / f"{name}.toml")
    for cid in metrics.chain:
        _assert_converges(cid, scn.depth(cid), dist[cid], harness[cid])
    return dist, harness_links


def _assert_links_sane(metrics: Metrics) -> None:
    for lname, lk in metrics.links.items():
        assert lk.samples > 0.8 * DURATION_S * 100, (lname, lk.samples)  # 100 Hz publish
        # The follower fits p(t - T) from samples around t - T = t - 0.5 s: they must arrive
        # well within T (latency includes any injected delay).
        assert lk.latency_p50_s < 0.1, (lname, lk.latency_p50_s)
        assert lk.stale_s == 0.0, (lname, lk.stale_s)


# ---------------------------------------------------------------------------- normal runs
def test_paper_scenario_converges_like_the_harness(tmp_path: Path) -> None:
    run, metrics, wall = _run_to_end(tmp_path, "paper")
    print(f"\n[paper] launcher wall time {wall:.1f} s for a {DURATION_S:g} s run")
    _assert_complete(run.out, ["L", "F1"], [("L", "F1")])
    for needle in ("L", "F1", "rms [mm]", "L->F1"):
        assert needle in run.stdout()
    _compare_with_harness("paper", run.out, metrics)
    _assert_links_sane(metrics)
    assert metrics.links["L->F1"].lost == 0  # an ideal link


@pytest.mark.slow
def test_chain3_every_follower_converges(tmp_path: Path) -> None:
    run, metrics, wall = _run_to_end(tmp_path, "chain3")
    print(f"\n[chain3] launcher wall time {wall:.1f} s")
    cars = ["L", "F1", "F2", "F3"]
    assert metrics.chain == cars
    _assert_complete(run.out, cars, [("L", "F1"), ("F1", "F2"), ("F2", "F3")])
    _compare_with_harness("chain3", run.out, metrics)
    _assert_links_sane(metrics)


@pytest.mark.slow
def test_jitter_loss_link_is_impaired_and_follower_converges(tmp_path: Path) -> None:
    run, metrics, wall = _run_to_end(tmp_path, "jitter_loss")
    print(f"\n[jitter_loss] launcher wall time {wall:.1f} s")
    _assert_complete(run.out, ["L", "F1"], [("L", "F1")])
    _, harness_links = _compare_with_harness("jitter_loss", run.out, metrics)
    _assert_links_sane(metrics)
    lk, hk = metrics.links["L->F1"], harness_links["L->F1"]
    print(f"harness L->F1: samples {hk.samples} lost {hk.lost} "
          f"injected p50 {1e3 * hk.injected_delay_p50_s:.2f} ms")
    assert lk.lost > 0
    # Bernoulli p = 0.05 over n samples: within 4 binomial standard deviations.
    n, p = lk.samples, 0.05
    assert abs(lk.lost / n - p) <= 4 * math.sqrt(p * (1 - p) / n), (lk.lost, n)
    # Uniform jitter on [0, 40 ms]: median 20 ms; 1000 samples put it within a few ms.
    assert 0.015 <= lk.injected_delay_p50_s <= 0.025, lk.injected_delay_p50_s
    assert lk.latency_p50_s >= lk.injected_delay_p50_s


# ---------------------------------------------------------------------------- interruptions
def _start_long(tmp_path: Path, scenario: str = "paper") -> LaunchedRun:
    run = launch(SCENARIOS / f"{scenario}.toml", tmp_path / "run", "--duration", str(LONG_S),
                 "--quiet")
    # past the clutch (eps = 2.5 s), so the recorder's metrics have an [eps, end] window
    wait_running(run, ["L", "F1"], INTERRUPT_AT_S, START_TIMEOUT_S)
    pids = wait_for(lambda: (p := run.pids()) and {"recorder", "car-L", "car-F1"} <= set(p) and p,
                    10.0, "processes.json naming every child")
    assert all(not pid_gone(p) for p in pids.values()), pids
    return run


@pytest.mark.parametrize(("sig", "code"), [
    (signal.SIGINT, 130), pytest.param(signal.SIGTERM, 143, marks=pytest.mark.slow)],
                         ids=["sigint", "sigterm"])
def test_signal_to_the_launcher_stops_everything_and_keeps_the_data(
    tmp_path: Path, sig: signal.Signals, code: int,
) -> None:
    run = _start_long(tmp_path)
    try:
        t0 = time.monotonic()
        os.kill(run.pid, sig)  # the launcher only, as a terminal's Ctrl-C to the foreground job
        rc = wait_exit(run, STOP_TIMEOUT_S)
        print(f"\n[{sig.name}] exit {rc} after {time.monotonic() - t0:.1f} s")
        assert rc == code, f"{rc}\n{run.stdout()[-3000:]}\n{run.stderr()[-3000:]}"
        _assert_all_gone(run)
        metrics = _assert_readable(run.out, ["L", "F1"])
        assert metrics.cars["F1"].t_end_s < LONG_S - 1.0  # really stopped early
    finally:
        stop_all(run)


def test_second_ctrl_c_still_leaves_nothing_running(tmp_path: Path) -> None:
    """An impatient user: a second SIGINT while the launcher stops (bus.session: the second
    signal raises KeyboardInterrupt). Every child must still be gone and the tables readable;
    metrics.json is not required (the recorder is cut short by design)."""
    run = _start_long(tmp_path)
    try:
        pids = run.pids()
        assert pids is not None
        os.kill(run.pid, signal.SIGINT)
        # the first one was handled once the cars are stopping: then hurry the recorder
        wait_for(lambda: pid_gone(pids["car-L"]), STOP_TIMEOUT_S, "the cars to stop")
        os.kill(run.pid, signal.SIGINT)
        rc = wait_exit(run, STOP_TIMEOUT_S)
        print(f"\n[SIGINT x2] exit {rc}")
        # 130 whichever step the second signal interrupts (never an uncaught KeyboardInterrupt)
        assert rc == 130, f"{rc}\n{run.stdout()[-3000:]}\n{run.stderr()[-3000:]}"
        assert "Traceback" not in run.stderr(), run.stderr()[-3000:]
        _assert_all_gone(run)
        for cid in ("L", "F1"):
            table = read_table(run.out / "cars" / f"{cid}.parquet")
            assert table["t_s"].size > 0 and table["t_s"][-1] >= INTERRUPT_AT_S, cid
    finally:
        stop_all(run)


@pytest.mark.slow
def test_crashed_car_ends_the_run_with_exit_1(tmp_path: Path) -> None:
    run = _start_long(tmp_path)
    try:
        pids = run.pids()
        assert pids is not None
        t0 = time.monotonic()
        os.kill(pids["car-F1"], signal.SIGKILL)
        rc = wait_exit(run, STOP_TIMEOUT_S)
        print(f"\n[crash] exit {rc} after {time.monotonic() - t0:.1f} s")
        assert rc == 1, f"{rc}\n{run.stdout()[-3000:]}\n{run.stderr()[-3000:]}"
        _assert_all_gone(run)
        metrics = _assert_readable(run.out, ["L", "F1"])
        assert metrics.cars["L"].t_end_s < LONG_S - 1.0  # the leader was stopped too
        # `--quiet` means "print only errors" (formation/cli/app.py): which car crashed is an
        # error.
        output = run.stdout() + run.stderr()
        assert "car-F1" in output and "exited with code" in output, (
            "a quiet run must still say which car crashed (found missing at first: the message "
            f"went through the --quiet-silenced progress output). Output was:\n{output[-2000:]}")
    finally:
        stop_all(run)


@pytest.mark.slow
def test_killed_launcher_children_stop_on_their_own(tmp_path: Path) -> None:
    run = _start_long(tmp_path)
    try:
        pids = run.pids()
        assert pids is not None
        t0 = time.monotonic()
        os.kill(run.pid, signal.SIGKILL)
        assert run.proc.wait(timeout=10) == -signal.SIGKILL
        cars = {n: p for n, p in pids.items() if n.startswith("car-")}
        wait_for(lambda: all(pid_gone(p) for p in cars.values()), ORPHAN_TIMEOUT_S,
                 f"cars {cars} to stop after the launcher was killed")
        t_cars = time.monotonic() - t0
        wait_for(lambda: pid_gone(pids["recorder"]), RECORDER_ORPHAN_TIMEOUT_S,
                 "the recorder to finish after the launcher was killed")
        print(f"\n[launcher SIGKILL] cars gone after {t_cars:.1f} s, recorder after "
              f"{time.monotonic() - t0:.1f} s")
        assert not alive_children(pids)
        _assert_readable(run.out, ["L", "F1"])
        # The recorder kept recording the orphaned cars until they stopped: their final
        # reports (guards, chunk counts) reached it over the peers' direct links.
        info = load_metrics(run.out).run
        assert info.mode == "distributed"
        assert set(info.final_reports) == {"L", "F1"}, info.final_reports.keys()
        assert info.missing_chunks == {}
    finally:
        stop_all(run)


# ---------------------------------------------------------------------------- bad scenario
@pytest.mark.parametrize(
    ("edit", "field_path"),
    [
        (("use_disturbance = true", "use_disturbance = true\nbogus_field = 1"),
         "cars[1] (F1).follower.bogus_field"),
        (("duration_s = 40.0 ", 'duration_s = "long" '), "scenario.duration_s"),
    ],
    ids=["unknown_field", "wrong_type"],
)
def test_bad_scenario_exits_2_and_starts_nothing(
    tmp_path: Path, edit: tuple[str, str], field_path: str,
) -> None:
    bad = tmp_path / "bad_paper.toml"
    shutil.copyfile(SCENARIOS / "paper.toml", bad)
    text = bad.read_text()
    assert text.count(edit[0]) == 1
    bad.write_text(text.replace(edit[0], edit[1]))
    out = tmp_path / "run"
    run = launch(bad, out)
    try:
        rc = wait_exit(run, 30.0)
    finally:
        stop_all(run)
    output = run.stdout() + run.stderr()
    assert rc == 2, output
    assert str(bad) in output
    assert field_path in output, output
    assert not out.exists()
    assert read_pids(out) is None
    started = [d for d in Path("/proc").iterdir() if d.name.isdigit() and _cmdline_has(d, bad)]
    assert not started, started


def _cmdline_has(proc_dir: Path, path: Path) -> bool:
    try:
        return str(path).encode() in (proc_dir / "cmdline").read_bytes()
    except OSError:
        return False
