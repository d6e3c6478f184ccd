"""The recorder: conductor of a distributed run and the only writer of its run directory.

``formation record --scenario FILE --run-id RUN --out DIR`` (started by ``formation run``, or as
the ``recorder`` service of a compose file):

1. waits until every car of the scenario is alive (liveliness token) and reports ``waiting``;
2. sends the start message with the shared epoch: run-clock t = 0 at
   ``epoch = now + START_LEAD_S + preroll_s`` (UNIX s), repeated every 0.2 s until every car has
   left ``waiting`` (a sample published before a subscription has propagated is lost);
3. writes every telemetry chunk (`formation.process.telemetry.TableChunk`) to the run directory
   as it arrives (``cars/``, ``links/``, ``timing/``, ``body/``: complete Parquet part files at
   least every ``FLUSH_AFTER_S``, merged into one table per car and kind at the end,
   ``formation/rundir/directory.py``);
4. ends when every car has sent its final report and every chunk it announced has arrived
   (or a grace period after a car's liveliness token disappears: a crashed car), or on
   SIGINT/SIGTERM; then writes ``metrics.json`` and the figures from what it has. If the
   supervising launcher disappears, its cars stop on their own: the recorder keeps recording
   until they have (at most ``ORPHAN_GRACE_S``), so their last chunks and reports are kept.
   Data received is never discarded: on any end, the tables on disk are valid.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import zenoh

from agents.car import telemetry_schema
from bus.encodings import CONTROL, RECEIPT, encoding
from bus.keys import LAUNCHER_ID, RECORDER_ID, RunKeys
from bus.liveliness import BusLink, LivelinessWatcher, SupervisorWatch, declare_car_token
from bus.messages import Control, encode
from bus.session import StopFlag, undeclare_quietly
from formation.analysis.chain_metrics import cut_at_divergence
from formation.analysis.metrics import (
    blend_window,
    compute_metrics,
    error_series,
    with_error_columns,
)
from formation.analysis.metrics_file import write_metrics
from formation.analysis.metrics_model import DistributedRun, FinalReport, Metrics
from formation.analysis.realtime import realtime_metrics
from formation.analysis.recoveries import recovery_verdict
from formation.exit_codes import ExitCode
from formation.process.delivery import RECEIPT_FINAL_S, RECEIPT_S, SeqRanges
from formation.process.member import (
    SUPERVISOR_SEEN_S,
    RunMember,
)
from formation.process.restart import chunk_gaps
from formation.process.telemetry import (
    TABLE_NAMES,
    CarReport,
    Receipt,
    TableChunk,
    decode_chunk,
    decode_report,
    encode_receipt,
)
from formation.process.virtual_clock import ClockMode
from formation.rundir.directory import RunDirectory, TableWriter, write_json
from formation.rundir.meta import write_meta
from formation.scenario.document import Scenario
from formation.scenario.faults import killed_cars, killed_for_good
from formation.settings import Settings

log = logging.getLogger("formation.process.recorder")

START_LEAD_S = 1.0  # from sending the start message to the first pre-roll instant, s
START_REPEAT_S = 0.2
CRASH_GRACE_S = 1.0  # after a car's token disappears without a final report, s
FINAL_GRACE_S = 10.0  # after a final report (or its car's latest chunk since), for the rest, s
ORPHAN_GRACE_S = 5.0  # after the supervising launcher disappeared, s
FLUSH_AFTER_S = 1.0  # longest time received rows wait in memory before a part file, s
FLUSH_ROWS = 20_000  # or this many rows of one table
DRAIN_BATCH = 64  # telemetry chunks taken per pass of the recording loop
ALIVE_TIMEOUT_S = 60.0  # default wait for every car to be alive and waiting, s


class Recorder(RunMember):
    """Conducts one run and records it (see the module docstring).

    Parameters (besides `RunMember`'s): ``out`` the run directory; ``alive_timeout_s`` how long
    to wait for every car to be alive and waiting, s; ``live_port`` the live view's port (0: any
    free one; None: no live view).
    """

    def __init__(
        self,
        scenario: Scenario,
        run_id: str,
        out: Path,
        session: zenoh.Session,
        stop: StopFlag,
        supervised: bool = False,
        duration_s: float | None = None,
        alive_timeout_s: float = ALIVE_TIMEOUT_S,
        clock_mode: ClockMode = "real",
        lease_s: float = 1.0,
        settings: Settings | None = None,
        live_port: int | None = None,
    ) -> None:
        super().__init__(scenario, run_id, session, stop, supervised, duration_s, clock_mode,
                         lease_s, settings)
        self.alive_timeout_s = alive_timeout_s
        self.keys = RunKeys(run_id)
        self.cars = list(scenario.car_ids)
        # each car's telemetry columns: the runtime's, then its law's, then (virtual clock) its
        # observer's truth (agents.car)
        self.car_columns = {c.car_id: telemetry_schema(c, clock_mode == "virtual")
                            for c in self.sim.cars}
        self.rundir = RunDirectory(out)
        self.writers: dict[tuple[str, str], TableWriter] = {}
        self.chunks_seen: dict[tuple[str, str], SeqRanges] = {}
        self._receipt_due: set[str] = set()  # cars with chunks or a report since their receipt
        self._receipt_at: dict[str, float] = {}  # when each car's last receipt went out
        self.reports: dict[str, CarReport] = {}
        self.final: dict[str, CarReport] = {}
        self.final_at: dict[str, float] = {}
        self.gone_at: dict[str, float] = {}
        self.rejected_chunks = 0
        self.epoch_unix_s: float | None = None
        self.orphaned_at: float | None = None
        self.recording = _open_recording(scenario, self.rundir, self.duration_s, live_port)

    # ------------------------------------------------------------------ bus
    def _declare(self) -> None:
        s, k = self.session, self.keys
        self.token = declare_car_token(s, k, RECORDER_ID)
        self.telemetry_sub = s.declare_subscriber(
            k.telemetry_all(), zenoh.handlers.FifoChannel(65536)
        )
        self.status_sub = s.declare_subscriber(k.status_all(), zenoh.handlers.FifoChannel(4096))
        self.control_pub = s.declare_publisher(k.control(), encoding=encoding(CONTROL))
        self.receipt_pubs = {
            car: s.declare_publisher(k.receipt(car), encoding=encoding(RECEIPT),
                                     congestion_control=zenoh.CongestionControl.DROP)
            for car in self.cars}
        self.watcher = LivelinessWatcher(s, k)
        self.bus_link = BusLink(s, self.lease_s)  # a lost link is not a lost car or launcher
        self.supervisor = SupervisorWatch(self.watcher, self.bus_link, LAUNCHER_ID,
                                          SUPERVISOR_SEEN_S)

    def _undeclare(self) -> None:
        undeclare_quietly(self.telemetry_sub, self.status_sub, self.control_pub, self.token,
                          *self.receipt_pubs.values())
        self.watcher.close()
        self.bus_link.close()

    # ------------------------------------------------------------------ draining
    def _drain_status(self) -> None:
        while (sample := self.status_sub.try_recv()) is not None:
            report = decode_report(sample.payload.to_bytes())
            if isinstance(report, str):
                log.warning("rejected a status message (%s) on %s", report, sample.key_expr)
                continue
            if report.car not in self.cars or self.keys.car_of(str(sample.key_expr)) != report.car:
                log.warning("status for an unknown or mismatched car %r", report.car)
                continue
            self.reports[report.car] = report
            if report.state in ("stopped", "failed") and report.car not in self.final:
                self.final[report.car] = report
                self.final_at[report.car] = time.monotonic()
                self._receipt_due.add(report.car)

    def _drain_telemetry(self, max_chunks: int = DRAIN_BATCH) -> int:
        """Write up to `max_chunks` received chunks; the number taken. Bounded, so that a
        stream that never pauses (many cars, the virtual clock) still leaves the loop time for
        receipts, status and supervision."""
        n = 0
        while n < max_chunks and (sample := self.telemetry_sub.try_recv()) is not None:
            n += 1
            chunk = decode_chunk(sample.payload.to_bytes())
            if isinstance(chunk, str):
                self.rejected_chunks += 1
                log.warning("rejected a telemetry chunk (%s) on %s", chunk, sample.key_expr)
                continue
            if chunk.car not in self.cars or self.keys.car_of(str(sample.key_expr)) != chunk.car:
                self.rejected_chunks += 1
                log.warning("telemetry chunk for an unknown or mismatched car %r", chunk.car)
                continue
            self._write_chunk(chunk)
        return n

    def _writer(self, chunk: TableChunk) -> TableWriter | None:
        key = (chunk.car, chunk.table)
        w = self.writers.get(key)
        if w is None:
            if chunk.table == "cars":
                w = self.rundir.car_writer(chunk.car, FLUSH_ROWS, FLUSH_AFTER_S, True,
                                           self.car_columns[chunk.car])
            elif chunk.table == "timing":
                w = self.rundir.timing_writer(chunk.car, FLUSH_ROWS, FLUSH_AFTER_S, True)
            elif chunk.table == "body":
                w = self.rundir.body_writer(chunk.car, FLUSH_ROWS, FLUSH_AFTER_S, True)
            else:
                pred = self.scenario.car(chunk.car).follows
                if pred is None:
                    log.warning("link table from leader %r ignored", chunk.car)
                    return None
                w = self.rundir.link_writer(pred, chunk.car, FLUSH_ROWS, FLUSH_AFTER_S, True)
            if tuple(chunk.cols) != w.columns:
                log.error("chunk columns of %s/%s differ from the table's", *key)
                w.close()
                return None
            self.writers[key] = w
            self.chunks_seen[key] = SeqRanges()
        return w

    def _write_chunk(self, chunk: TableChunk) -> None:
        w = self._writer(chunk)
        if w is None:
            self.rejected_chunks += 1
            return
        if tuple(chunk.cols) != w.columns:
            self.rejected_chunks += 1
            return
        if not self.chunks_seen[(chunk.car, chunk.table)].add(chunk.seq):
            return  # a duplicate (a resend)
        self._receipt_due.add(chunk.car)
        if chunk.car in self.final_at:  # still arriving after the final report: wait on
            self.final_at[chunk.car] = time.monotonic()
        rows = chunk.to_array()
        try:
            w.append_rows(rows, chunk.seq)  # merged in chunk order: a resent chunk comes late
        except ValueError as exc:  # a value its column's dtype cannot hold: refused, counted
            self.rejected_chunks += 1
            log.error("rejected telemetry chunk %s of %s/%s: %s", chunk.seq, chunk.car,
                      chunk.table, exc)
            return
        self._record_mcap(chunk, rows)

    def _record_mcap(self, chunk: TableChunk, rows: Any) -> None:
        """Feed recording.mcap and the live view; a failure there never touches the tables."""
        if self.recording is None:
            return
        try:
            if chunk.table == "cars":
                self.recording.add_car_rows(chunk.car, chunk.cols, rows)
            elif chunk.table == "links":
                pred = self.scenario.car(chunk.car).follows
                if pred is not None:
                    self.recording.add_link_rows(pred, chunk.car, chunk.cols, rows)
        except Exception:  # noqa: BLE001 - the recording is a view; the tables are the data
            log.exception("recorder: recording.mcap failed; the tables go on")
            self._close_recording()

    def _close_recording(self) -> None:
        rec, self.recording = self.recording, None
        if rec is not None:
            try:
                rec.close()
            except Exception:  # noqa: BLE001
                log.exception("recorder: closing recording.mcap failed")

    def _send_receipts(self, force: bool = False) -> None:
        """Tell each car what has arrived (`formation.process.delivery`): when something new came,
        at most every RECEIPT_S; every RECEIPT_FINAL_S once its final report is in; now if
        `force`."""
        now = time.monotonic()
        for car in self.cars:
            final = car in self.final
            wait = RECEIPT_FINAL_S if final else RECEIPT_S
            due = force or car in self._receipt_due or final
            if not due or (not force and now - self._receipt_at.get(car, -wait) < wait):
                continue
            tables = {t: r.ranges() for (c, t), r in self.chunks_seen.items() if c == car}
            receipt = Receipt(car=car, tables=tables, final=final)
            try:
                self.receipt_pubs[car].put(encode_receipt(receipt))
            except Exception as exc:  # noqa: BLE001 - receipts are repeated; recording goes on
                log.warning("recorder: receipt for %s not sent: %s", car, exc)
            self._receipt_at[car] = now
            self._receipt_due.discard(car)

    # ------------------------------------------------------------------ phases
    def _check_supervisor(self) -> None:
        """The launcher gone: its cars stop on their own; record them until they have, then end.

        Stopping at once would lose the cars' last chunks and final reports; waiting is bounded
        by ORPHAN_GRACE_S.
        """
        if not self.supervised:
            return
        now = time.monotonic()
        if self.orphaned_at is None:
            why = self.supervisor.verdict()
            if why is not None:
                log.warning("recorder: the launcher is %s; recording the cars until they stop",
                            why)
                self.orphaned_at = now
        elif now - self.orphaned_at > ORPHAN_GRACE_S:
            log.warning("recorder: cars still not done %.0f s after the launcher went; ending",
                        ORPHAN_GRACE_S)
            self.stop.set()

    def _wait_ready(self) -> bool:
        deadline = time.monotonic() + self.alive_timeout_s
        while not self.stop.is_set():
            self.watcher.poll()
            self._drain_status()
            self._drain_telemetry()
            self._check_supervisor()
            if self.orphaned_at is not None:
                return False  # the launcher died before the start: nothing will start
            alive = self.watcher.alive
            waiting = {c for c, r in self.reports.items() if r.state == "waiting"}
            if all(c in alive and c in waiting for c in self.cars):
                return True
            if time.monotonic() > deadline:
                missing = [c for c in self.cars if c not in alive or c not in waiting]
                raise TimeoutError(
                    f"recorder: cars not ready within {self.alive_timeout_s:g} s: {missing}"
                )
            time.sleep(0.01)
        return False

    def _start(self) -> None:
        epoch = time.time() + START_LEAD_S + self.preroll_s
        self.epoch_unix_s = epoch
        msg = encode(Control(kind="start", run_id=self.run_id, epoch_unix_s=epoch))
        t_zero = time.monotonic() + START_LEAD_S + self.preroll_s
        next_send = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            self._drain_status()
            self._drain_telemetry()
            self.watcher.poll()
            started = all(
                c in self.reports and self.reports[c].state != "waiting" for c in self.cars
            )
            if started or now > t_zero:
                return
            if now >= next_send:
                self.control_pub.put(msg)
                next_send = now + START_REPEAT_S
            time.sleep(0.005)

    def _done(self) -> bool:
        now = time.monotonic()
        if not self.bus_link.settled() and not self.bus_link.gave_up():
            self.gone_at.clear()  # cut off from the router: no car is known to be gone
            return False
        for car in self.cars:
            if car in self.final:
                if not self._complete(car) and now - self.final_at[car] < FINAL_GRACE_S:
                    return False
                continue
            if car not in self.watcher.alive:
                t_gone = self.gone_at.setdefault(car, now)
                if now - t_gone < CRASH_GRACE_S:
                    return False
                continue
            self.gone_at.pop(car, None)
            return False
        return True

    def _complete(self, car: str) -> bool:
        announced = self.final[car].chunks
        for table, n in announced.items():  # per process: formation/process/restart.py
            if chunk_gaps(self.chunks_seen.get((car, table), ()), n) > 0:
                return False
        return True

    def _record(self) -> None:
        while not self.stop.is_set():
            self.watcher.poll()
            self._drain_status()
            got = self._drain_telemetry()
            self._send_receipts()
            self._check_supervisor()
            if self._done():
                self._send_receipts(force=True)  # so that every car may close now
                return
            if not got:
                for w in self.writers.values():
                    w.flush_if_due()
                time.sleep(0.01)

    def run(self) -> int:
        """The whole conduct-and-record cycle; the process's exit code."""
        self._declare()
        try:
            if self._wait_ready():
                self._start()
                self._record()
            # Drain what is still in flight (also after a stop request).
            t_end = time.monotonic() + 0.3
            while time.monotonic() < t_end:
                self._drain_status()
                if not self._drain_telemetry():
                    time.sleep(0.02)
                self._send_receipts()
            if self.stop.is_set():
                stop = encode(Control(kind="stop", run_id=self.run_id))
                self.control_pub.put(stop)
        finally:
            for key, w in self.writers.items():
                try:
                    w.close()  # merges the table's parts
                except Exception:  # noqa: BLE001 - the parts stay readable; close the others
                    log.exception("recorder: could not merge the table %s/%s", *key)
            self._close_recording()
            self._undeclare()
        self._finalize()
        failed = [c for c, r in self.final.items() if r.state == "failed"]
        killed = killed_cars(self.scenario.faults)  # declared kills send no final report
        missing = [c for c in self.cars if c not in self.final and c not in killed]
        if failed or missing:
            log.error("recorder: failed cars %s, cars without a final report %s", failed, missing)
            return 1
        gaps = {c: g for c in self.cars if (g := self._chunk_gaps(c))}
        if gaps:
            log.error("recorder: chunks announced but never received (tables incomplete): %s",
                      gaps)
            return ExitCode.INCOMPLETE
        return 0

    # ------------------------------------------------------------------ results
    def _finalize(self) -> None:
        if self.epoch_unix_s is None:  # never started: no car has ticked
            log.error("recorder: the run never started; no metrics.json")
            return
        try:
            info = DistributedRun(
                run_id=self.run_id,
                clock=self.clock_mode,
                epoch_unix_s=self.epoch_unix_s,
                rejected_telemetry_chunks=self.rejected_chunks,
                missing_chunks={c: g for c in self.cars if (g := self._chunk_gaps(c))},
                final_reports={c: final_report(r) for c, r in self.final.items()},
            )
            finalize_run(self.rundir, self.scenario, self.final, info, self.duration_s)
        except Exception:  # noqa: BLE001 - the tables on disk stay valid whatever happens here
            log.exception("recorder: metrics or figures failed; the tables are kept")

    def _chunk_gaps(self, car: str) -> dict[str, int]:
        gaps: dict[str, int] = {}
        report = self.final.get(car)
        for table in TABLE_NAMES:
            seen = self.chunks_seen.get((car, table), SeqRanges())
            n = chunk_gaps(seen, report.chunks.get(table, 0) if report else None)
            if n > 0:
                gaps[table] = n
        return gaps


def _open_recording(scenario: Scenario, run: RunDirectory, duration_s: float,
                    live_port: int | None) -> Any:
    """The run's Recording (recording.mcap, and the live view on `live_port` when given: 0 any
    free port), or None if it cannot be opened (the run goes on without it, said in the log)."""
    # lazy: foxglove-sdk only where recording.mcap is written
    from formation.rundir.recording import for_scenario

    try:
        rec = for_scenario(scenario, run.recording_path, live_port, duration_s)
    except Exception:  # noqa: BLE001 - e.g. the live port is taken: record the tables anyway
        log.exception("recorder: recording.mcap / live view could not be opened")
        return None
    if rec.port is not None:

        write_json(run.log_dir / "live.json", {"host": "127.0.0.1", "port": rec.port})
        log.warning("live view: ws://127.0.0.1:%d (Foxglove WebSocket)", rec.port)
    return rec


def final_report(report: CarReport) -> FinalReport:
    """What metrics.json keeps of a car's final report: what the tables cannot say. Its guards,
    history outcomes and rejections go to the car's and the link's figures; the progress
    figures of its last interval (error, samples, latency) are superseded by the tables'."""
    return FinalReport(
        state=report.state,
        t_s=report.t_s,
        message=report.message,
        chunks={t: n for t, n in report.chunks.items() if n > 0},  # the tables it writes
        runtime=dict(report.runtime) if report.runtime else None,
    )


def finalize_run(
    run: RunDirectory,
    scenario: Scenario,
    reports: dict[str, CarReport],
    info: DistributedRun,
    duration_s: float | None = None,
) -> Metrics | None:
    """Compute ``metrics.json`` and the figures from the tables on disk; return the metrics.

    ``info``: the run as the recorder saw it; ``duration_s``: the run's duration when it
    overrode the scenario's, s."""
    # lazy: matplotlib only at the end of a run
    from formation.analysis.plots import plot_run

    run.consolidate()  # parts left by an interrupted recording
    telemetry = {c: t for c, t in run.read_telemetry().items() if len(t.get("t_s", ())) > 0}
    if not telemetry:
        log.error("no telemetry recorded in %s", run.path)
        return None
    sim = scenario.to_sim_config()
    cars = list(sim.cars)  # a car without telemetry (died early) gets null metrics
    eps = {c.car_id: c.clutch_eps_s for c in cars}
    links = run.read_links()
    timing = run.read_timing()
    guards = {c: r.guards for c, r in reports.items() if r.guards}
    history = {c: r.history_outcomes for c, r in reports.items() if r.history_outcomes}
    rejected: dict[tuple[str, str], dict[str, int]] = {}
    for c, r in reports.items():
        pred = scenario.car(c).follows
        if pred is not None:
            rejected[(pred, c)] = dict(r.rejected)
    series = cut_at_divergence(error_series(telemetry, cars), telemetry)
    tables = compute_metrics(
        telemetry, links, cars, eps, timing, guards, rejected, history,
        blend_window_s=blend_window(sim.reference), series=series, kind=info.clock,
    )
    end = sim.timing.duration_s if duration_s is None else float(duration_s)
    realtime = None
    if info.clock == "real":
        rates = {c.car_id: sim.timing.control_rate_hz for c in cars}
        realtime = realtime_metrics(timing, rates, {c: r.runtime for c, r in reports.items()})
    metrics = Metrics.assemble(
        tables, run=info, realtime=realtime,
        recovery=recovery_verdict(tables.cars, end, killed_for_good(scenario.faults)))
    write_metrics(run, metrics)
    for car_id, table in telemetry.items():
        run.write_telemetry(car_id, with_error_columns(table, series[car_id]))
    write_meta(run)
    plot_run(run.path)
    return metrics


__all__ = ["Recorder", "final_report", "finalize_run"]
