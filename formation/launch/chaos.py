"""``formation chaos``: a randomised fault campaign and the invariants checked after it.

A campaign draws a fault schedule (formation/scenario/chaos.py) from a seed, writes it to the run
directory *before* anything runs (``chaos/schedule.csv``, which stays as drawn, and
``faults.csv``, which the launcher then rewrites with the times it applied each action), writes
the scenario with that schedule to ``chaos/scenario.toml``, runs it (``formation run``:
distributed on the real clock by default, ``clock="virtual"``, or in this process with
``clock="inprocess"``) and checks, from the run directory, one verdict per invariant:

- ``no reversal``: no car's telemetry ever has a speed below 0 (``v_mps``).
- ``recovery``: after every loss event of ``metrics.json`` (formation/analysis/recoveries.py)
  whose predecessor (or, for the leader, whose own computer) came back, the car's local error
  (``err_local_m``) is below 1 mm within ``RECOVERY_LIMIT_S`` of the return and stays there until
  the next fault of the schedule starts (or the run ends): the window of ``metrics.json``'s own
  ``time_to_1mm_s`` runs to the car's next loss and so also counts the transients that a later
  fault upstream causes. A return that the next fault follows within ``RECOVERY_LIMIT_S``,
  before the car is back, is not judged (counted in the verdict's text). A car whose predecessor
  never came back is at rest at the end, and no
  car's telemetry ends early unless the schedule killed it for good.
- ``no divergence``: no car has ``diverged_at_s``.
- ``nothing lost``: distributed, the recorder misses no announced chunk, rejected none, every car
  not killed by the schedule sent its final report, and no car gave a chunk up; in one process
  there is no transport to lose anything on.
- ``clean end``: the launcher exited 0 and no process it named in ``log/processes.json`` is
  alive after it.

The campaign's exit code (`formation.exit_codes.ExitCode`): the launcher's when it failed,
else ``NOT_RECOVERED`` when recovery or divergence fails, ``INCOMPLETE`` when something was lost,
``FAILED`` for a reversal or a leftover process, ``OK`` when every invariant holds.
"""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formation.analysis.metrics_file import MetricsFileError, read_metrics
from formation.analysis.metrics_model import DistributedRun, Metrics
from formation.analysis.recoveries import (
    ERROR_BOUND_M,
    REST_SPEED_MPS,
    STOP_TOL_S,
    stranded_cars,
)
from formation.exit_codes import ExitCode
from formation.launch.inprocess import run_inprocess
from formation.rundir.directory import RunDirectory, read_table
from formation.scenario.budget import duration_problem
from formation.scenario.chaos import ChaosSection, draw_faults
from formation.scenario.document import Scenario, parse_scenario
from formation.scenario.faults import (
    FAULTS_CSV,
    FaultSection,
    killed_cars,
    killed_for_good,
    write_faults_csv,
)
from formation.scenario.overrides import read_toml
from formation.scenario.toml_out import dumps_toml

CHAOS_DIR = "chaos"
SCHEDULE_FILE = "schedule.csv"
SCENARIO_FILE = "scenario.toml"
RECOVERY_LIMIT_S = 10.0  # a returned predecessor is tracked within 1 mm this soon, s
CLOCKS = ("real", "virtual", "inprocess")
INVARIANTS = ("no reversal", "recovery", "no divergence", "nothing lost", "clean end")


@dataclass(frozen=True)
class Verdict:
    """One invariant's verdict: its name, whether it holds, and what was seen."""

    name: str
    ok: bool
    detail: str

    def line(self) -> str:
        return f"{'PASS' if self.ok else 'FAIL'}  {self.name}: {self.detail}"


@dataclass
class CampaignResult:
    """What a campaign did: the run directory, its schedule, the launcher's exit code, the
    verdicts, the worst time back within 1 mm (s; None without a recovery) and the code."""

    path: Path
    faults: list[FaultSection]
    launcher_code: int
    verdicts: list[Verdict] = field(default_factory=list)
    worst_recovery_s: float | None = None

    @property
    def exit_code(self) -> int:
        if self.launcher_code != 0:
            return self.launcher_code
        bad = {v.name for v in self.verdicts if not v.ok}
        if bad & {"recovery", "no divergence"}:
            return ExitCode.NOT_RECOVERED
        if "nothing lost" in bad:
            return ExitCode.INCOMPLETE
        return ExitCode.FAILED if bad else ExitCode.OK

    def kinds(self) -> dict[str, int]:
        """Faults drawn per kind."""
        return dict(Counter(f.kind for f in self.faults))


def chaos_scenario(scenario_path: Path, seed: int | None, minutes: float
                   ) -> tuple[Scenario, dict[str, Any], list[FaultSection]]:
    """The scenario file with its ``[chaos]`` table (its defaults without one; `seed` over its
    seed), a run of `minutes` and the drawn schedule as its ``[[faults]]``; its data; the
    schedule. ValueError naming the option for a bad seed or length; ScenarioError for a bad
    file."""
    if not (isinstance(minutes, float | int) and math.isfinite(minutes) and minutes > 0):
        raise ValueError(f"--minutes must be a positive number, got {minutes}")
    if seed is not None and seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    data = read_toml(scenario_path)
    base = parse_scenario(data, scenario_path)
    chaos = base.chaos or ChaosSection()
    if seed is not None:
        chaos = chaos.model_copy(update={"seed": int(seed)})
    duration = 60.0 * float(minutes)
    if (why := duration_problem(len(base.cars), duration, base.scenario.control_rate_hz,
                                "--minutes")):
        raise ValueError(why)
    faults = draw_faults(chaos, base.car_ids, duration)
    out = dict(data)
    out["scenario"] = {**data["scenario"], "duration_s": duration}
    out["chaos"] = chaos.model_dump(mode="json")
    out["faults"] = [f.model_dump(mode="json", exclude_none=True) for f in faults]
    return parse_scenario(out, scenario_path), out, faults


def schedule_rows(faults: Sequence[FaultSection]) -> list[dict[str, Any]]:
    """faults.csv rows of the schedule as drawn: every action at its planned time, not applied
    yet (``t_applied_s`` empty)."""
    acts = {"kill": ("kill",), "pause": ("stop", "cont"), "partition": ("partition", "heal"),
            "restart": ("kill", "restart")}
    return [{"car": f.car, "kind": f.kind, "action": a, "t_planned_s": t, "t_applied_s": None,
             "pid": ""}
            for f in faults for a, t in zip(acts[f.kind], (f.at_s, f.until_s), strict=False)]


class Campaign:
    """One seed's campaign over one scenario file (module docstring)."""

    def __init__(self, scenario_path: Path, out: Path, seed: int | None, minutes: float,
                 clock: str = "real") -> None:
        if clock not in CLOCKS:
            raise ValueError(f"--clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
        self.scenario, self._data, self.faults = chaos_scenario(scenario_path, seed, minutes)
        if clock == "virtual" and (computer := sorted(
                {f.kind for f in self.faults if f.kind != "partition"})):
            raise ValueError(
                f"chaos.kinds: the virtual clock applies only partitions at run-clock times "
                f"(the launcher signals processes on the wall clock); drop {', '.join(computer)}")
        self.out, self.clock = out, clock

    def prepare(self) -> RunDirectory:
        """Write the schedule (``chaos/schedule.csv`` and ``faults.csv``) and the scenario
        (``chaos/scenario.toml``) into the run directory, before anything runs."""
        run = RunDirectory(self.out)
        d = run.path / CHAOS_DIR
        d.mkdir(parents=True, exist_ok=True)
        rows = schedule_rows(self.faults)
        write_faults_csv(d / SCHEDULE_FILE, rows)
        write_faults_csv(run.path / FAULTS_CSV, rows)
        (d / SCENARIO_FILE).write_text(
            dumps_toml(self._data, ["a fault campaign drawn by formation chaos"]),
            encoding="utf-8")
        return run

    def run(self, quiet: bool = True) -> CampaignResult:
        """Prepare, run and check."""
        run = self.prepare()
        if self.clock == "inprocess":
            run_inprocess(self.scenario, run.path, plots=False)
            code = 0
        else:
            cmd = [sys.executable, "-m", "formation", "run", str(run.path / CHAOS_DIR /
                   SCENARIO_FILE), "--out", str(run.path), "--clock", self.clock]
            if quiet:
                cmd.append("--quiet")
            code = subprocess.run(cmd, stdin=subprocess.DEVNULL, check=False).returncode
        result = CampaignResult(run.path, self.faults, code)
        result.verdicts, result.worst_recovery_s = check_invariants(
            self.scenario, run, code, distributed=self.clock != "inprocess")
        return result


def check_invariants(scenario: Scenario, run: RunDirectory, launcher_code: int,
                     distributed: bool) -> tuple[list[Verdict], float | None]:
    """The verdict of every invariant (module docstring) and the worst time back within 1 mm
    (s; None without a recovery), from the run directory."""
    try:
        metrics = read_metrics(run.path)
    except MetricsFileError as exc:
        metrics, why = None, str(exc)
    else:
        why = f"no metrics.json in {run.path}"
    if metrics is None:
        missing = [Verdict(n, False, why) for n in INVARIANTS[:-1]]
        return [*missing, _clean_end(run, launcher_code, distributed)], None
    recovery, worst = _recovery(scenario, run, metrics)
    return [_no_reversal(scenario, run), recovery, _no_divergence(metrics),
            _nothing_lost(scenario, metrics, distributed),
            _clean_end(run, launcher_code, distributed)], worst


def _no_reversal(scenario: Scenario, run: RunDirectory) -> Verdict:
    bad = []
    for c in scenario.cars:
        try:
            tel = read_table(run.path / "cars" / f"{c.id}.parquet")
        except (FileNotFoundError, ValueError) as exc:
            bad.append(f"{c.id}: no telemetry ({exc})")
            continue
        v = np.asarray(tel["v_mps"], dtype=np.float64)
        neg = np.nonzero(v < 0.0)[0]
        if neg.size:
            t = np.asarray(tel["t_s"], dtype=np.float64)
            bad.append(f"{c.id}: v = {v[neg[0]]:.3g} m/s at t = {t[neg[0]]:.3f} s")
    return Verdict("no reversal", not bad, "; ".join(bad) or "every speed >= 0")


def _recovery(scenario: Scenario, run: RunDirectory, metrics: Metrics
              ) -> tuple[Verdict, float | None]:
    """The recovery verdict and the worst time back within 1 mm, s (module docstring)."""
    bad, times = [], []
    interrupted = 0
    gone = killed_for_good(scenario.faults)
    stranded = stranded_cars(metrics.cars, gone)  # a car killed for good ahead: they rest
    starts = sorted(f.at_s for f in scenario.faults)
    end = scenario.scenario.duration_s
    n = 0
    for cid, c in metrics.cars.items():
        if cid in gone:
            continue
        if c.t_end_s is None or end - c.t_end_s > STOP_TOL_S:
            bad.append(f"{cid}: its telemetry ends at t = {c.t_end_s} s, before {end:g} s")
            continue
        tel = read_table(run.path / "cars" / f"{cid}.parquet")
        t = np.asarray(tel["t_s"], dtype=np.float64)
        e = np.asarray(tel["err_local_m"], dtype=np.float64)
        for r in c.recoveries or []:
            n += 1
            if r.returned_s is None or cid in stranded:
                v = c.final_speed_mps
                if v is None or abs(v) > REST_SPEED_MPS:
                    bad.append(f"{cid}: its predecessor is gone since t = {r.lost_s:.2f} s and "
                               f"it is not at rest ({v} m/s at the end)")
                continue
            cutoff = min((a for a in starts if a > r.returned_s), default=end)
            back = time_back(t, e, r.returned_s, cutoff)
            if back is None and cutoff - r.returned_s < RECOVERY_LIMIT_S:
                interrupted += 1  # the next fault came before the limit: not judged
                continue
            if back is None or back > RECOVERY_LIMIT_S:
                seen = "never" if back is None else f"after {back:.2f} s"
                bad.append(f"{cid}: within {1e3 * ERROR_BOUND_M:g} mm {seen} of the return at "
                           f"t = {r.returned_s:.2f} s (limit {RECOVERY_LIMIT_S:g} s, next fault "
                           f"at {cutoff:.2f} s)")
            else:
                times.append(back)
    worst = max(times, default=None)
    ok_text = (f"{n} loss events, worst time back within 1 mm "
               + ("-" if worst is None else f"{worst:.2f} s")
               + (f", {interrupted} cut short by the next fault before "
                  f"{RECOVERY_LIMIT_S:g} s (not judged)" if interrupted else ""))
    return Verdict("recovery", not bad, "; ".join(bad) or ok_text), worst


def time_back(t: np.ndarray, e: np.ndarray, back: float, cutoff: float) -> float | None:
    """From `back` until the error e stays below ERROR_BOUND_M up to `cutoff` (the next fault
    or the run's end), s; None when it is not below at the last tick before the cutoff."""
    win = np.nonzero((t >= back) & (t < cutoff))[0]
    if win.size == 0 or not e[win[-1]] < ERROR_BOUND_M:
        return None
    above = win[~(e[win] < ERROR_BOUND_M)]
    return 0.0 if above.size == 0 else float(t[above[-1] + 1] - back)


def _no_divergence(metrics: Metrics) -> Verdict:
    bad = [f"{cid} diverged at t = {c.diverged_at_s:.3f} s" for cid, c in metrics.cars.items()
           if c.diverged_at_s is not None]
    return Verdict("no divergence", not bad, "; ".join(bad) or "no car diverged")


def _nothing_lost(scenario: Scenario, metrics: Metrics, distributed: bool) -> Verdict:
    if not distributed:
        return Verdict("nothing lost", True, "one process: no transport")
    info = metrics.run
    if not isinstance(info, DistributedRun):
        return Verdict("nothing lost", False, f"metrics.json says the run was {info.mode}")
    bad = [f"{car}.{table}: {n} chunks never received"
           for car, tables in info.missing_chunks.items() for table, n in tables.items() if n]
    if info.rejected_telemetry_chunks:
        bad.append(f"the recorder rejected {info.rejected_telemetry_chunks} chunks")
    killed = killed_cars(scenario.faults)
    for c in scenario.car_ids:
        rep = info.final_reports.get(c)
        if rep is None:
            if c not in killed:
                bad.append(f"{c}: no final report")
            continue
        rt = rep.runtime
        if rt is not None:
            for name in ("telemetry_lost_cars", "telemetry_lost_links", "telemetry_lost_timing",
                         "delivery_unconfirmed_dropped"):
                if getattr(rt, name):
                    bad.append(f"{c}: {name} = {getattr(rt, name)}")
    sent = sum(sum(r.chunks.values()) for r in info.final_reports.values())
    return Verdict("nothing lost", not bad,
                   "; ".join(bad) or f"every announced chunk recorded ({sent} in final reports)")


def _clean_end(run: RunDirectory, launcher_code: int, distributed: bool) -> Verdict:
    bad = [] if launcher_code == 0 else [f"the launcher exited {launcher_code}"]
    if distributed:
        for name, pid in _pids(run.log_dir / "processes.json").items():
            if _alive_formation_process(pid):
                bad.append(f"{name} (PID {pid}) still running")
    return Verdict("clean end", not bad, "; ".join(bad) or "exit 0, no process left")


def _pids(path: Path) -> dict[str, int]:
    import json

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return {str(k): int(v) for k, v in data.items()} if isinstance(data, dict) else {}


def _alive_formation_process(pid: int) -> bool:
    """A live (not zombie) process with that PID running Python's formation code."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    state = stat.rsplit(")", 1)[-1].split()[0]
    return state != "Z" and (b"formation" in cmdline or b"agents" in cmdline)


def read_schedule(path: Path) -> list[dict[str, str]]:
    """``chaos/schedule.csv`` (or ``faults.csv``) as rows of strings."""
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))
