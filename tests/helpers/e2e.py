"""Helpers of the end-to-end launcher tests: start ``formation run`` like a terminal would,
wait on conditions with deadlines, check that no process is left, compare with the harness.

Every launcher is started in its own session and process group (``start_new_session=True``),
its output in files next to (not inside) the run directory. ``stop_all`` ends the launcher and
every PID named in ``<run>/log/processes.json`` that is still a ``formation`` process, by PID.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
PYTHON = ROOT / ".venv" / "bin" / "python"
SCENARIOS = ROOT / "scenarios"
POLL_S = 0.05


@dataclass
class LaunchedRun:
    """One ``formation run`` subprocess and where its output goes."""

    proc: subprocess.Popen[bytes]
    out: Path
    stdout_path: Path
    stderr_path: Path

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def pids(self) -> dict[str, int] | None:
        """``<run>/log/processes.json``, or None while absent or half written."""
        return read_pids(self.out)


def launch(scenario: Path, out: Path, *extra: str,
           env: dict[str, str] | None = None) -> LaunchedRun:
    """Start ``python -m formation run SCENARIO --out OUT [extra]`` from the project root, with
    this process's environment and `env` (e.g. ``FORMATION_*`` settings) added."""
    tag = out.name
    stdout_path = out.parent / f"{tag}.stdout"
    stderr_path = out.parent / f"{tag}.stderr"
    with open(stdout_path, "wb") as so, open(stderr_path, "wb") as se:
        proc = subprocess.Popen(
            [str(PYTHON), "-m", "formation", "run", str(scenario), "--out", str(out), *extra],
            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=so, stderr=se, start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )
    return LaunchedRun(proc, out, stdout_path, stderr_path)


def read_pids(out: Path) -> dict[str, int] | None:
    """The PIDs of ``<out>/log/processes.json`` or None (absent or not yet valid JSON)."""
    p = out / "log" / "processes.json"
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return {str(k): int(v) for k, v in data.items()}


def wait_for(cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Poll ``cond`` every POLL_S until it is truthy (its value); AssertionError at the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(POLL_S)


def proc_state(pid: int) -> str | None:
    """The state letter of /proc/<pid>/stat (``R``, ``S``, ``Z``, ...), None if absent."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[0]


def pid_gone(pid: int) -> bool:
    """True when the process no longer runs: absent or a zombie awaiting its reaper."""
    return proc_state(pid) in (None, "Z")


def _is_formation(pid: int) -> bool:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return b"formation" in cmd


def alive_children(pids: dict[str, int]) -> dict[str, int]:
    """The entries of processes.json (launcher excluded) whose process still runs."""
    return {n: p for n, p in pids.items() if n != "launcher" and not pid_gone(p)}


def stop_all(run: LaunchedRun) -> None:
    """Kill the launcher and every still-running formation PID of processes.json, by PID."""
    pids = run.pids() or {}
    if run.proc.poll() is None:
        run.proc.kill()
    for name, pid in pids.items():
        if name == "launcher" or pid_gone(pid) or not _is_formation(pid):
            continue
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    try:
        run.proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass


def last_time_s(table: Path) -> float:
    """t_s of the last row recorded so far of a growing table (its part files), NaN if none."""
    from formation.rundir.directory import read_table

    try:
        t = read_table(table)["t_s"]
    except (OSError, ValueError, KeyError):
        return float("nan")
    return float(t[-1]) if t.size else float("nan")


def wait_running(run: LaunchedRun, cars: list[str], t_min_s: float, timeout_s: float) -> None:
    """Wait until every car's ``cars/<id>.parquet`` holds rows past run time ``t_min_s``."""

    def ready() -> bool:
        if run.proc.poll() is not None:
            raise AssertionError(
                f"launcher exited early ({run.proc.returncode}):\n{run.stdout()}\n{run.stderr()}"
            )
        return all(last_time_s(run.out / "cars" / f"{c}.parquet") >= t_min_s for c in cars)

    wait_for(ready, timeout_s, f"cars {cars} running past t = {t_min_s} s")


def wait_exit(run: LaunchedRun, timeout_s: float) -> int:
    """The launcher's exit code; AssertionError (with its output) past the deadline."""
    try:
        return run.proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(
            f"launcher still running after {timeout_s:g} s:\n{run.stdout()[-3000:]}"
        ) from exc


# ---------------------------------------------------------------------------- comparisons
@dataclass(frozen=True)
class CarErrors:
    """Error statistics of one car (m): the [eps, end] window and the last seconds."""

    rms_eps_m: float  # time-weighted (trapezoid) RMS over [eps, end]
    max_eps_m: float
    max_post_clutch_m: float  # max over [eps, eps + 1 s]: the transient the car must shrink
    max_late_m: float  # max over [end - late_s, end]
    rms_late_m: float


def time_rms(t_s: np.ndarray, e: np.ndarray, t_a: float, t_b: float) -> float:
    """Time-weighted RMS of ``e`` over [t_a, t_b] (trapezoid over the rows in it), m.

    Rows of a distributed run are not uniform when the loop skips deadlines (bursts of skipped
    ticks right after the clutch closes), so a plain mean over rows weights the error unevenly;
    integrating over time compares a real-time loop with the harness's uniform 1 kHz grid.
    """
    m = (t_s >= t_a) & (t_s <= t_b) & np.isfinite(e)
    t, x = t_s[m], e[m]
    if t.size < 2:
        return float("nan")
    return float(np.sqrt(np.trapezoid(x * x, t) / (t[-1] - t[0])))


def error_stats(
    telemetry: dict[str, Any], cars: Any, eps_s: dict[str, float], end_s: float, late_s: float,
) -> dict[str, CarErrors]:
    """Per car error statistics (leader e_L, follower local e_k) with formation.analysis.metrics."""
    from formation.analysis.metrics import chain_from_json, chain_info, error_series, window_stats

    chain = chain_info(cars) if isinstance(cars, tuple) else chain_from_json(cars)
    series = error_series(telemetry, chain)
    out: dict[str, CarErrors] = {}
    for cid, s in series.items():
        eps = eps_s[cid]
        _, max_e = window_stats(s.t_s, s.error_m, eps, end_s)
        rms_e = time_rms(s.t_s, s.error_m, eps, end_s)
        _, max_pc = window_stats(s.t_s, s.error_m, eps, eps + 1.0)
        _, max_l = window_stats(s.t_s, s.error_m, end_s - late_s, end_s)
        rms_l = time_rms(s.t_s, s.error_m, end_s - late_s, end_s)
        vals = (rms_e, max_e, max_pc, max_l, rms_l)
        out[cid] = CarErrors(*(float("nan") if v is None else float(v) for v in vals))
    return out


def harness_errors(
    scenario: Path, duration_s: float, late_s: float,
) -> tuple[dict[str, CarErrors], dict[str, Any]]:
    """Run the one-process harness on ``scenario`` for ``duration_s``; error stats and links."""
    from agents.harness import simulate
    from formation.analysis.metrics import compute_metrics
    from formation.launch.inprocess import build_links
    from formation.scenario.document import load_scenario

    scn = load_scenario(scenario)
    cfg = scn.to_sim_config()
    cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, duration_s=duration_s))
    res = simulate(cfg, build_links(scn))
    eps = {c.car_id: c.clutch_eps_s for c in res.config.cars}
    end = duration_s - 1.0 / cfg.timing.control_rate_hz
    stats = error_stats(res.telemetry, res.config.cars, eps, end, late_s)
    links = compute_metrics(res.telemetry, res.links, res.config.cars, eps,
                            kind="inprocess").links
    return stats, links


def run_errors(out: Path, end_s: float, late_s: float) -> dict[str, CarErrors]:
    """Error statistics of a distributed run directory (same windows as the harness)."""
    from formation.rundir.directory import RunDirectory
    from formation.scenario.document import load_scenario

    run = RunDirectory(out, create=False)
    cfg = load_scenario(run.scenario_path).to_sim_config()
    eps = {c.car_id: c.clutch_eps_s for c in cfg.cars}
    resolved = run.read_resolved()
    if resolved is None:
        raise AssertionError(f"{out}: no scenario.resolved.json")
    return error_stats(run.read_telemetry(), resolved["cars"], eps, end_s, late_s)


def fmt_mm(v: float) -> str:
    return "nan" if not np.isfinite(v) else f"{1e3 * v:.3f}"
