"""``formation run``: one process per car on the embedded bus, a recorder, progress, a summary.

The launcher owns its children
------------------------------
It hosts the Zenoh router of the run in its own process (`bus.session.EmbeddedRouter`, loopback
ephemeral port) unless the scenario or ``FORMATION_ZENOH_CONNECT`` names external routers, starts
the recorder and one ``formation car`` process per car (each in its own session and process group,
output in ``<run>/log/``), declares its own liveliness token, shows progress, and at the end
prints a summary table from ``metrics.json``. What a child is told comes as flags (scenario, run
id, clock, duration, the recorder's live port) and as its settings: the environment it is started
with is the launcher's own settings with the run's bus (endpoints, mode, lease, PKI) set in them
(`formation.settings.Settings.child_environ`), the rest of the launcher's environment inherited.
``<run>/log/processes.json`` names the PID of the launcher and of every child, for whoever needs
to check that nothing keeps running.

- Normal end: the cars stop at ``duration_s``; the recorder writes metrics and figures and exits.
- A car crashes (non-zero exit): a ``stop`` message goes to every car, the others are ended
  (SIGTERM, then SIGKILL after a deadline), the recorder keeps and finalises what it has.
- Ctrl-C or SIGTERM to the launcher: the same orderly stop; exit code 130 or 143.
- The launcher is killed (SIGKILL): its liveliness token vanishes; cars and the recorder are
  started ``--supervised``, notice within milliseconds, stop and finalise on their own.
Only processes the launcher started are ended, by PID (their own process groups).
"""

from __future__ import annotations

import logging
import math
import os
import signal
import subprocess
import sys
import time
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import zenoh

from agents.config import preroll_s
from bus.encodings import CONTROL, encoding
from bus.keys import LAUNCHER_ID, RunKeys, new_run_id
from bus.liveliness import declare_car_token
from bus.messages import Control, encode
from bus.session import (
    EmbeddedRouter,
    StopFlag,
    install_signal_handlers,
    open_session,
    undeclare_quietly,
)
from formation.analysis.metrics_file import MetricsFileError, read_metrics
from formation.analysis.metrics_model import Metrics
from formation.analysis.realtime import check_realtime
from formation.analysis.recoveries import check_recovery
from formation.analysis.summary import summary_table
from formation.exit_codes import ExitCode, interrupted_by
from formation.launch.crowded import bus_plan, raise_router_threads
from formation.launch.faults import FaultClock, FaultRunner
from formation.process.telemetry import CarReport, decode_report
from formation.process.virtual_clock import VIRTUAL_SLOWDOWN_ALLOWANCE, virtual_progress
from formation.rundir.directory import RunDirectory, write_json
from formation.scenario.document import Scenario
from formation.scenario.models import Ros2Section
from formation.settings import Settings

log = logging.getLogger("formation.launch.launcher")

TERM_GRACE_S = 5.0  # SIGTERM -> SIGKILL for cars, s
RECORDER_GRACE_S = 60.0  # time the recorder gets to write metrics and figures after a stop, s
PROGRESS_S = 1.0
STARTUP_ALLOWANCE_S = 90.0  # process start-up, waiting for every car, the start handshake, s
FINISH_ALLOWANCE_S = 90.0  # final chunks, metrics and figures, s


@dataclass
class Child:
    """A process the launcher started."""

    name: str
    proc: subprocess.Popen[bytes]
    log_file: IO[bytes]

    @property
    def pid(self) -> int:
        return self.proc.pid


def _python_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "formation", *args]


class Launcher:
    """Runs a scenario as separate processes (see the module docstring).

    Parameters
    ----------
    scenario, scenario_path : the validated scenario and its file (the children read it).
    out : the run directory.
    settings : the launcher's settings (its environment); its children's are derived from them.
    duration_s : override of the scenario's duration, s.
    quiet : print only errors.
    clock_mode : "real" or "virtual"; None: the scenario's.
    strict_realtime : exit with ``ExitCode.NOT_REALTIME`` when a car did not hold real time.
    live_port : serve the run live on this port (0: any free one); None: no live view.
    ros2 : the ROS 2 view's settings given to every car (``--ros2``, docs/ros2.md); None: the
        scenario's ``[ros2]``.
    """

    def __init__(
        self, scenario: Scenario, scenario_path: Path, out: Path, settings: Settings,
        duration_s: float | None = None, quiet: bool = False,
        clock_mode: str | None = None, strict_realtime: bool = False,
        live_port: int | None = None, ros2: Ros2Section | None = None,
    ) -> None:
        self.scenario = scenario
        self.ros2 = scenario.ros2 if ros2 is None else ros2
        self.settings = settings
        self.live_port = live_port
        self.clock_mode = clock_mode or scenario.scenario.clock
        self.strict_realtime = strict_realtime
        # virtual clock: wall time of the first report past waiting and of the last final one
        self._t_wall_start = self._t_sim_start = self._t_wall_end = math.nan
        self.scenario_path = scenario_path
        self.rundir = RunDirectory(out)
        self.duration_s = duration_s
        self.quiet = quiet
        self.run_id = new_run_id()
        self.keys = RunKeys(self.run_id)
        self.children: list[Child] = []
        self._last_progress = ""
        self.reports: dict[str, CarReport] = {}
        self._faults: FaultRunner | None = None
        self._fault_clock: FaultClock | None = None
        self.secure_pki: Path | None = None  # secure profile (formation.secure.profile): its PKI
        self.child_changes: dict[str, Any] = {}  # Settings fields the run's bus sets in children

    # ------------------------------------------------------------------ children
    def _spawn(self, name: str, args: list[str], env: dict[str, str]) -> Child:
        log_file = open(self.rundir.log_dir / f"{name}.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen(
            _python_cmd(*args), stdin=subprocess.DEVNULL, stdout=log_file,
            stderr=subprocess.STDOUT, env=env, start_new_session=True,
        )
        child = Child(name, proc, log_file)
        self.children.append(child)
        write_json(self.rundir.log_dir / "processes.json",
                   {"launcher": os.getpid(), **{c.name: c.pid for c in self.children}})
        return child

    def child_settings(self, connect: list[str], mode: str) -> Settings:
        """The settings every child gets: the launcher's, with the run's bus in them."""
        mode = "client" if self.clock_mode == "virtual" and mode == "peer" else mode
        return self.settings.updated(zenoh_connect=list(connect), zenoh_mode=mode,
                                     **self.child_changes)

    def _start_children(self, connect: list[str], mode: str) -> None:
        env = self.child_settings(connect, mode).child_environ()
        write_json(self.rundir.log_dir / "bus.json",  # for `formation echo --run RUN_DIR`
                   {"run_id": self.run_id, "connect": list(connect)})
        env.setdefault("PYTHONUNBUFFERED", "1")
        common = ["--scenario", str(self.scenario_path), "--run-id", self.run_id, "--supervised",
                  "--clock", self.clock_mode]
        if self.duration_s is not None:
            common += ["--duration", repr(float(self.duration_s))]
        live = [] if self.live_port is None else ["--live", str(int(self.live_port))]
        self._spawn("recorder", ["record", *common, "--out", str(self.rundir.path), *live], env)
        self._car_args = (common, env)  # for a restart (formation/process/restart.py)
        ros2 = (["--ros-domain", str(self.ros2.domain_id), "--ros-namespace",
                 self.ros2.namespace] + (["--ros2"] if self.ros2.enabled else []))
        for car in self.scenario.chain_order():
            self._spawn(f"car-{car}", ["car", *common, "--car", car, *self._state_args(car),
                                       *ros2], env)

    def _state_args(self, car: str) -> list[str]:
        """``--state-file`` for a car with a declared restart (formation/process/restart.py)."""
        if any(f.car == car and f.kind == "restart" for f in self.scenario.faults):
            return ["--state-file", str(self.rundir.log_dir / f"state-{car}.bin")]
        return []

    def _respawn(self, car: str, n: int) -> int | None:
        """Start restart n of `car` (a [[faults]] restart); its PID, None without an epoch."""
        epoch = self._fault_clock.epoch_unix_s if self._fault_clock is not None else math.nan
        if not math.isfinite(epoch):
            return None
        common, env = self._car_args
        return self._spawn(f"car-{car}-r{n}", ["car", *common, "--car", car,
                                               *self._state_args(car), "--restart", str(n),
                                               "--epoch", repr(epoch)], env).pid

    def _stop_children(self, session: zenoh.Session | None) -> None:
        """Orderly stop: stop message, SIGTERM to cars, then the recorder finalises."""
        if session is not None:
            try:

                session.put(self.keys.control(), encode(Control(kind="stop", run_id=self.run_id)),
                            encoding=encoding(CONTROL))
            except Exception:  # noqa: BLE001 - best effort; signals follow
                pass
        cars = [c for c in self.children if c.name != "recorder"]
        for c in cars:
            _signal(c, signal.SIGTERM)
        _wait_all(cars, TERM_GRACE_S)
        for c in cars:
            _signal(c, signal.SIGKILL)
        rec = [c for c in self.children if c.name == "recorder"]
        for c in rec:
            _signal(c, signal.SIGTERM)
        _wait_all(rec, RECORDER_GRACE_S)

    def _reap(self) -> None:
        """Last resort on every path: no child of ours keeps running."""
        for c in self.children:
            if c.proc.poll() is None:
                _signal(c, signal.SIGKILL)
        _wait_all(self.children, 5.0)
        for c in self.children:
            c.log_file.close()

    # ------------------------------------------------------------------ progress
    def _drain_reports(self, sub: Any) -> None:
        while (sample := sub.try_recv()) is not None:
            r = decode_report(sample.payload.to_bytes())
            if isinstance(r, CarReport) and r.car in self.scenario.car_ids:
                self.reports[r.car] = r
                if r.state != "waiting" and not math.isfinite(self._t_wall_start):
                    self._t_wall_start, self._t_sim_start = time.monotonic(), r.t_s
                if r.state in ("stopped", "failed") and not math.isfinite(self._t_wall_end) and all(
                    x.state in ("stopped", "failed") for x in self.reports.values()
                ) and len(self.reports) == len(self.scenario.car_ids):
                    self._t_wall_end = time.monotonic()

    def _progress_line(self) -> str:
        parts = []
        t = max((r.t_s for r in self.reports.values() if math.isfinite(r.t_s)), default=math.nan)
        for car in self.scenario.chain_order():
            r = self.reports.get(car)
            if r is None:
                parts.append(f"{car}: -")
                continue
            text = f"{car}: {r.state}"
            if math.isfinite(r.error_m):
                text += f" |e| {r.error_m:.4f} m"
            if self.scenario.car(car).follows is not None and r.state != "waiting":
                lat = f"{1e3 * r.latency_p50_s:.2f} ms" if math.isfinite(r.latency_p50_s) else "-"
                text += f" rx {r.samples} lost {r.lost} lat {lat} stale {r.stale_s:.2f} s"
            parts.append(text)
        if self.clock_mode == "virtual":  # the slowest car sets the pace
            t = min((r.t_s for r in self.reports.values() if math.isfinite(r.t_s)),
                    default=math.nan)
            end = self._t_wall_end if math.isfinite(self._t_wall_end) else time.monotonic()
            wall = end - self._t_wall_start
            return virtual_progress(t, t - self._t_sim_start, wall) + " | " + " | ".join(parts)
        return f"t = {t:7.2f} s | " + " | ".join(parts)

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        """Run the scenario; the exit code."""
        self.rundir.write_scenario(source=self.scenario_path)
        resolved = self.scenario.resolved_dict()
        if self.duration_s is not None:  # what the cars actually ran
            resolved["scenario"]["duration_s"] = float(self.duration_s)
        self.rundir.write_resolved(resolved)
        stop = StopFlag()
        install_signal_handlers(stop)
        external = self.settings.bus_settings(self.scenario.bus).connect
        router: EmbeddedRouter | None = None
        session_cm: AbstractContextManager[zenoh.Session] | None = None
        session: zenoh.Session | None = None
        code = 1
        try:
            if self.secure_pki is not None:
                # lazy: cryptography only for --secure
                from formation.launch.secure_bus import SecureBus

                secure = SecureBus(self.scenario_path, self.scenario, self.secure_pki,
                                       self.rundir.log_dir, self.settings)
                session_cm = secure
                session = secure.__enter__()
                connect, mode = [secure.endpoint], "client"
                self.child_changes["pki"] = self.secure_pki  # identities: the children's names
            elif external:
                settings = self.settings.bus_settings(self.scenario.bus)
                session_cm = open_session(settings)
                session = session_cm.__enter__()
                connect, mode = list(settings.connect), settings.mode
            else:
                plan = bus_plan(len(self.scenario.car_ids),
                                self.scenario.to_sim_config().timing.control_rate_hz,
                                self.clock_mode, "lease_ms" in self.scenario.bus.model_fields_set,
                                self.settings)
                router = EmbeddedRouter(plan.router_settings()).start()
                session = router.session
                connect, mode = [router.endpoint], "peer"
                if plan.lease_ms is not None:  # every process of the run has the router's lease
                    self.child_changes["zenoh_lease_ms"] = plan.lease_ms
                if plan.why:  # crowded or virtual (formation/launch/crowded.py)
                    done = raise_router_threads(plan.router_priority)
                    log.info("bus plan: %s; %s", plan.why, done)
                    self._say(f"{'crowded run' if plan.crowded else 'bus'}: {plan.why}; {done}")
            token = declare_car_token(session, self.keys, LAUNCHER_ID)
            status = session.declare_subscriber(
                self.keys.status_all(), zenoh.handlers.FifoChannel(4096)
            )
            self._say(f"run {self.run_id}: {self.scenario.summary()}")
            self._say(f"bus: {'external ' if external else 'embedded router '}{connect[0]}; "
                      f"run directory {self.rundir.path}")
            self._start_children(connect, mode)
            self._faults = FaultRunner(self.scenario.faults, {
                c.name[4:]: c.pid for c in self.children if c.name.startswith("car-")},
                self.rundir.path, self._respawn) if self.scenario.faults else None
            self._fault_clock = (FaultClock(session, self.keys.control(), self.run_id)
                                 if self._faults is not None else None)
            try:
                code = self._monitor(stop, status, session)
            finally:
                if self._faults is not None:
                    self._faults.finish()
                if self._fault_clock is not None:
                    self._fault_clock.close()
                undeclare_quietly(status, token)
        except KeyboardInterrupt:  # the second Ctrl-C: no more waiting
            self._error("interrupted again: ending every process now; the tables are kept, "
                        "metrics.json may be missing (formation plot RUN redraws the figures)")
            code = 130
        except Exception as exc:  # noqa: BLE001 - reported, children still cleaned up
            log.exception("launcher failed")
            print(f"formation run: {type(exc).__name__}: {exc}", file=sys.stderr)
            self._stop_children(session)
            code = 1
        finally:
            self._reap()
            if session_cm is not None:
                session_cm.__exit__(None, None, None)
            if router is not None:
                router.close()
        metrics = self._summary()
        if code == 0:
            code = check_recovery(metrics.recovery if metrics else None, self._error)
        if code == 0 and self.clock_mode == "real":
            code = check_realtime(metrics.realtime if metrics else None, self.strict_realtime,
                                  self._error)
        return code

    def _overdue_after_s(self) -> float:
        """How long a healthy run can take, from the children's start to the recorder's end, s."""
        sim = self.scenario.to_sim_config()
        tm = sim.timing
        preroll = preroll_s(sim)
        duration = tm.duration_s if self.duration_s is None else float(self.duration_s)
        if self.clock_mode == "virtual":  # a stalled car fails on its own (HORIZON_WAIT_S)
            duration *= VIRTUAL_SLOWDOWN_ALLOWANCE * len(self.scenario.car_ids)
        return STARTUP_ALLOWANCE_S + preroll + duration + FINISH_ALLOWANCE_S

    def _monitor(self, stop: StopFlag, status: Any, session: zenoh.Session) -> int:
        next_progress = time.monotonic() + PROGRESS_S
        overdue_at = time.monotonic() + self._overdue_after_s()
        recorder = next(c for c in self.children if c.name == "recorder")
        while True:
            self._drain_reports(status)
            if time.monotonic() > overdue_at:
                self._error(f"the run is overdue ({self._overdue_after_s():.0f} s since its "
                            f"processes started); stopping it (logs in {self.rundir.log_dir})")
                self._stop_children(session)
                return ExitCode.FAILED
            if stop.is_set():
                signum = stop.signum if stop.signum is not None else signal.SIGINT
                self._say(f"stopping on signal {signal.Signals(signum).name}; keeping the data")
                self._stop_children(session)
                return interrupted_by(signum)
            nap = 0.05
            if self._faults is not None and self._faults.pending:
                # set together with self._faults:
                t_now = self._fault_clock.now()  # type: ignore[union-attr]
                if math.isfinite(t_now):  # run clock from the start message's epoch
                    for line in self._faults.poll(t_now):
                        self._say(line)
                    nap = min(nap, max(0.001, self._faults.next_due_s() - t_now))
            killed = self._faults.killed_pids if self._faults is not None else set()
            crashed = [
                c for c in self.children
                if c is not recorder and c.proc.poll() not in (None, 0)
                and c.pid not in killed  # a declared kill is not a crash
            ]
            if crashed:
                c = crashed[0]
                self._error(f"{c.name} exited with code {c.proc.returncode} "
                            f"(see {self.rundir.log_dir / (c.name + '.log')}); stopping the run")
                self._stop_children(session)
                return ExitCode.FAILED
            rc = recorder.proc.poll()
            if rc is not None:
                cars = [c for c in self.children if c is not recorder]
                _wait_all(cars, TERM_GRACE_S)
                bad = [c for c in cars if c.proc.poll() != 0 and c.pid not in killed]
                if rc != 0 or bad:
                    why = ("some telemetry never arrived (metrics.json: missing_chunks)"
                           if rc == ExitCode.INCOMPLETE else f"recorder exited with {rc}")
                    self._error(f"{why}; cars not ended cleanly: {[c.name for c in bad]} "
                                f"(logs in {self.rundir.log_dir})")
                    self._stop_children(session)
                    return (ExitCode.INCOMPLETE if rc == ExitCode.INCOMPLETE and not bad
                            else ExitCode.FAILED)
                return ExitCode.OK
            now = time.monotonic()
            if now >= next_progress:
                line = self._progress_line()
                if line != self._last_progress:  # the end of a run: once, not every second
                    self._say(line)
                    self._last_progress = line
                next_progress = now + PROGRESS_S
            time.sleep(nap)

    # ------------------------------------------------------------------ output
    def _say(self, text: str) -> None:
        if not self.quiet:
            print(text, flush=True)

    def _error(self, text: str) -> None:
        print(f"formation run: {text}", file=sys.stderr, flush=True)

    def _summary(self) -> Metrics | None:
        try:
            metrics = read_metrics(self.rundir)
        except MetricsFileError as exc:
            self._error(f"{exc} (tables kept)")
            return None
        if metrics is None:
            print(f"no metrics.json in {self.rundir.path} (tables kept)")
            return None
        print(summary_table(metrics))
        print(f"run directory: {self.rundir.path}")
        return metrics


def _signal(child: Child, sig: int) -> None:
    """Signal one child's process group (it was started in its own session), by PID."""
    if child.proc.poll() is not None:
        return
    try:
        os.killpg(child.pid, sig)
    except ProcessLookupError:
        pass
    except PermissionError:
        child.proc.send_signal(sig)


def _wait_all(children: list[Child], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for c in children:
        remaining = max(0.0, deadline - time.monotonic())
        try:
            c.proc.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            pass


