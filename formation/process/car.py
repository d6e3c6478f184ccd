"""One car as an OS process: the real-time I/O shell around `agents.car.Car`.

``formation car --scenario FILE --car ID --run-id RUN`` runs one car
of a scenario on the run clock. Only this module reads a clock for a car; the car itself
(`agents.car.Car`: plant, sensor, controller, reference history) is pure.

Lifecycle
---------
1. *waiting*: open the Zenoh session, declare the liveliness token, subscribe to the control key
   and (followers) to the pose key of the car followed, and report ``waiting`` on the status key
   every 0.2 s until a ``start`` control message brings the run's epoch (UNIX s of run-clock 0).
2. *preroll*, t in [-preroll_s, 0): the car drives straight at its initial speed and heading
   (docs/equations.md, choice 4) and publishes its measured position at the publish rate, so that a
   follower holds p_{k-1}(t - T) from its first control tick on.
3. *running*, t in [0, duration_s): the loop of ``formation/process/rt_loop.py`` on the nominal grid
   t_k = k / rate: sleep until t_k, drain the pose subscription (arrivals stamped), the copies
   due at t_k into the history, ``Car.tick(t_k, 1 / rate)`` (measure, control, apply), publish the
   measured position when a publish instant is due (source time t_k), record the row. A late
   tick runs at once with its own t_k (catch-up, never skipped): the plant advances exactly one
   period per tick, so the physics stays the exact sampled-data system. ``--clock virtual``
   replaces steps 2-3 by ``formation/process/virtual_clock.py`` (simulated time, the harness's
   schedule).
4. *stopped*: flush every table, send the final report, close the session. A ``stop`` control
   message, SIGINT or SIGTERM ends the loop early the same way (exit code 0); a supervised car
   (``--supervised``) also stops when the launcher's liveliness token disappears.

Recorded data never goes to a local file: rows are batched (`formation.process.telemetry`) every
``CHUNK_S`` and published reliably on the car's telemetry key for the recorder, so a car on another
machine is recorded like a local one. Loop timing per tick: ``lateness_s`` (sampling time minus
deadline), ``compute_s`` (CPU wall time of the tick's work), ``sample_to_actuation_s`` (from the
sampling time to the input being applied), ``skipped`` (ticks jumped over just before this one
after the computer was frozen; late ticks are caught up, never skipped).
``formation/analysis/realtime.py`` judges from these columns whether the car held real time.

Unsynchronised clocks (``[cars.clock] offset_s, drift_ppm``): the car runs and stamps its pose
samples on its own clock, t_car = (1 + drift_ppm 1e-6) t + offset_s, as a real car would; its
telemetry rows are written with the true run-clock time t (the ground truth every error in
``metrics.json`` needs), its timing rows with its own clock's deadlines.

Limitation, stated: the simulated plant applies u_k at the sampling time; the measured
sample-to-actuation time (tens of microseconds) is recorded, not fed back into the plant.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from agents.car import Car, TickRecord
from agents.delayed_reference import PositionSample
from agents.plant import sensor_rng
from agents.references import make_reference
from bus.clock import RunClock
from bus.encodings import CAR_REPORT, TABLE_CHUNK, encoding
from bus.impairment import LinkImpairment
from bus.keys import LAUNCHER_ID, RunKeys
from bus.liveliness import (
    BusLink,
    LivelinessWatcher,
    PredecessorWatch,
    SupervisorWatch,
    declare_car_token,
)
from bus.messages import Control, PoseSample, new_incarnation
from bus.session import StopFlag, undeclare_quietly
from bus.subscription import (
    MessageSubscriber,
    PosePublisher,
    PoseSubscriber,
    fifo_capacity_for,
)
from formation.exit_codes import ExitCode
from formation.process.delivery import FINAL_CONFIRM_S, STOP_CONFIRM_S, DeliveryLedger
from formation.process.member import (
    SUPERVISOR_SEEN_S,
    RunMember,
)
from formation.process.restart import RESTART_SEQ_BASE, RestartArgs, StateFile, run_restarted
from formation.process.rt_loop import (
    apply_car_scheduling,
    freeze_startup,
    preroll_realtime,
    run_realtime,
    sleep_until,
    warm_up,
)
from formation.process.telemetry import CarReport, decode_receipt, encode_chunk, encode_report
from formation.process.telemetry_sender import TelemetrySender
from formation.process.virtual_clock import (
    ClockMode,
    VirtualInbox,
    VirtualPublisher,
    run_virtual,
)
from formation.rundir.schema import BODY_COLUMNS, TIMING_COLUMNS
from formation.scenario.document import Scenario
from formation.scenario.models import Ros2Section
from formation.settings import Settings
from linklog import LINK_COLUMNS

if TYPE_CHECKING:
    from formation.ros2.body import RobotPlant

log = logging.getLogger("formation.car")

CHUNK_S = 0.1  # telemetry batching period, s
REPORT_S = 0.5  # progress report period, s
VIRTUAL_CHUNK_S = 1.0  # telemetry batching under the virtual clock, simulated s (a car may run
# many times faster than real time; a recorder fed 0.1 s chunks fell behind and lost some)
WAITING_REPORT_S = 0.2
EPOCH_WAIT_S = 60.0  # how long a car waits for the run's start message (--epoch-wait-s), s
MAX_START_LEAD_S = 60.0  # a start epoch further ahead than pre-roll + this is refused, s
WARM_UP_WAIT_S = 0.5  # warm_up_telemetry: how long to wait for the warm-up puts, s
FINAL_REPORT_S = 0.2  # the final report is repeated this often until the recorder confirms it, s


@dataclass
class _Tables:
    """Row buffers of one car, flushed as telemetry chunks."""

    cars: list[tuple[float, ...]]
    timing: list[tuple[float, ...]]
    seq: dict[str, int]


class CarProcess(RunMember):
    """The real-time runner of one car (see the module docstring).

    Parameters
    ----------
    scenario : the validated scenario.
    car_id : which of its cars this process runs.
    run_id : the run's id (keys of the run).
    session : an open Zenoh session.
    stop : set by signals (and by a ``stop`` message or a lost launcher).
    supervised : stop when the launcher's liveliness token disappears.
    duration_s : overrides the scenario's duration when given.
    epoch_wait_s : how long to wait for the start message, s.
    settings : the process's settings (scheduling, garbage collector, virtual-clock wait); None:
        every default.
    """

    def __init__(
        self,
        scenario: Scenario,
        car_id: str,
        run_id: str,
        session: zenoh.Session,
        stop: StopFlag,
        supervised: bool = False,
        duration_s: float | None = None,
        epoch_wait_s: float = EPOCH_WAIT_S,
        clock_mode: ClockMode = "real",
        restart: RestartArgs | None = None,
        lease_s: float = 1.0,
        settings: Settings | None = None,
        ros2: Ros2Section | None = None,
    ) -> None:
        super().__init__(scenario, run_id, session, stop, supervised, duration_s, clock_mode,
                         lease_s, settings)
        self.car_id = car_id
        self.epoch_wait_s = float(epoch_wait_s)
        self.cfg = next(c for c in self.sim.cars if c.car_id == car_id)
        reference = make_reference(self.sim.reference) if self.cfg.role == "leader" else None
        self.ros2 = scenario.ros2 if ros2 is None else ros2  # the view's settings (docs/ros2.md)
        self.body_cfg = scenario.car(car_id).body
        if self.body_cfg.kind == "ros2" or self.ros2.enabled:
            if clock_mode != "real":
                raise ValueError(f"car {car_id}: ROS 2 (a view or a body) needs the real-time "
                                 f"clock, not {clock_mode!r}")
        self.robot_plant: RobotPlant | None = None
        if self.body_cfg.kind == "ros2":
            # lazy: rosbags (formation/ros2/) only for a car that speaks ROS 2
            from formation.ros2.body import RobotPlant

            self.robot_plant = RobotPlant(self.cfg.limits, self.cfg.initial)  # type: ignore
        # as the harness does; the observer's truth on the virtual clock (agents/laws/gpi_truth.py)
        self.car = Car(self.cfg, reference, sensor_rng(self.sim, car_id),
                       body=self.robot_plant, truth=clock_mode == "virtual")
        self.body: Any = None  # formation.ros2.body.Ros2Body of a ROS 2 body (_declare)
        self.ros_view: Any = None  # formation.ros2.view.Ros2View with the view on (_declare)
        self.ros_node: Any = None
        self.actuate: Callable[[float, TickRecord], None] | None = None  # rt_loop's hooks
        self.view: Callable[[float, TickRecord], None] | None = None
        self._reference = reference
        clock_cfg = scenario.car(car_id).clock
        self.clock_offset_s = float(clock_cfg.offset_s)
        self.clock_drift_ppm = float(clock_cfg.drift_ppm)
        self.keys = RunKeys(run_id)
        self.tables = _Tables(cars=[], timing=[], seq={"cars": 0, "links": 0, "timing": 0})
        if self.body_cfg.kind == "ros2":
            self.tables.seq["body"] = 0
        self.state = "waiting"
        self.stale_ticks = 0
        self._latencies: list[float] = []
        self._last_error = math.nan
        self.t_last = math.nan
        self.chunk_s, self.report_s = CHUNK_S, REPORT_S
        if clock_mode == "virtual":  # simulated seconds: fewer, larger chunks for the recorder
            self.chunk_s = VIRTUAL_CHUNK_S
        self.inbox: VirtualInbox | None = None
        self._next_wait_report = 0.0
        self._mode = 0
        self._pose_seq = 0
        self.incarnation = new_incarnation()  # this process's run of the car (bus/messages.py)
        self.ignored_starts = 0
        self.rejected_receipts = 0  # receipts that failed validation (formation.process.delivery)
        self.epoch_unix_s = math.nan  # run-clock 0 (UNIX s), once the start message came
        self.restart = restart or RestartArgs()  # formation/process/restart.py
        self.state_file = StateFile(self.restart.state_file) if self.restart.state_file else None
        if self.restart.number:
            self.tables.seq = {k: self.restart.number * RESTART_SEQ_BASE for k in self.tables.seq}
        self.scheduling = "time-shared"  # what apply_rt_options did (final report)
        self.host_steal: dict[str, float] = {}  # set by rt_loop.run_realtime (final report)
        ids = list(scenario.car_ids)  # flushes staggered over the chunk period (rt_loop)
        self.car_index = ids.index(car_id)
        self.flush_phase = self.car_index / len(ids)

    # ------------------------------------------------------------------ bus objects
    def _declare(self) -> None:
        s, k = self.session, self.keys
        self.token = declare_car_token(s, k, self.car_id)
        self.bus_link = BusLink(s, self.lease_s)  # a lost link is not a lost launcher
        self.control = MessageSubscriber(s, k.control(), Control, fifo_capacity=64)
        self.status_pub = s.declare_publisher(
            k.status(self.car_id), congestion_control=zenoh.CongestionControl.DROP,
            encoding=encoding(CAR_REPORT),
        )
        self.telemetry_pub = s.declare_publisher(
            k.telemetry(self.car_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE, encoding=encoding(TABLE_CHUNK),
        )
        # every chunk held until the recorder's receipt names it (formation/process/delivery.py)
        self.ledger = DeliveryLedger()
        self.receipts = s.declare_subscriber(k.receipt(self.car_id),
                                             zenoh.handlers.RingChannel(4))  # the newest counts
        # puts off the control thread: a reliable put that blocks would stall the loop
        self.sender = TelemetrySender(self.telemetry_pub.put, name=f"telemetry-{self.car_id}",
                                      on_sent=self.ledger.put)
        self.pose_sub: PoseSubscriber | None = None
        follower = self.cfg.role == "follower"
        real = self.clock_mode == "real"
        self.watcher = LivelinessWatcher(s, k) if self.supervised or (follower and real) else None
        self.pred_watch = (PredecessorWatch(self.watcher, str(self.cfg.follows), self)
                           if follower and real and self.watcher is not None else None)
        self.supervisor = (SupervisorWatch(self.watcher, self.bus_link, LAUNCHER_ID,
                                           SUPERVISOR_SEEN_S)
                           if self.supervised and self.watcher is not None else None)
        if self.clock_mode == "virtual":
            self._declare_virtual()
            return
        self._declare_ros2()
        self.pose_pub = PosePublisher(s, k.pose(self.car_id))
        if self.cfg.role == "follower":
            pred = str(self.cfg.follows)
            imp_cfg = self.scenario.link_impairments()[(pred, self.car_id)]
            seed = self.scenario.link_seeds()[(pred, self.car_id)]
            # The subscriber keeps the bounded ground-truth log; the impairment need not.
            impairment = (
                None if imp_cfg.is_ideal else LinkImpairment(imp_cfg, seed, record=False)
            )
            self.pose_sub = PoseSubscriber(
                s, k.pose(pred), pred, impairment=impairment,
                fifo_capacity=fifo_capacity_for(self.sim.timing.publish_rate_hz, 2.0),
            )

    def _declare_ros2(self) -> None:
        """The car's ROS 2 node: its view (``ros2.enabled``) and its robot body, if any."""
        if not (self.ros2.enabled or self.body is not None or self.body_cfg.kind == "ros2"):
            return
        # lazy: rosbags (formation/ros2/) only for a car that speaks ROS 2
        from formation.ros2.body import Ros2Body
        from formation.ros2.node import RosNode
        from formation.ros2.view import Ros2View

        self.ros_node = RosNode(self.session, self.ros2.domain_id, self.ros2.namespace,
                                self.car_id)
        if self.ros2.enabled:
            self.ros_view = Ros2View(self.session, self.car_id, self.ros2.domain_id,
                                     self.ros2.namespace, self._reference,
                                     self.sim.timing.duration_s if self.duration_s is None
                                     else self.duration_s, node=self.ros_node)
            self.view = self._view_tick
        if self.body_cfg.kind == "ros2":
            b = self.body_cfg
            assert self.robot_plant is not None  # built with the car (__init__)
            self.body = Ros2Body(self.ros_node, b.namespace, b.cmd_vel, b.odom, self.robot_plant,
                                 self.cfg.reconstruction.stale_timeout_s, self._true_time)
            self.actuate = self._actuate

    def _true_time(self, t_car_s: float) -> float:
        """Run-clock seconds of the car's own clock's ``t_car_s`` (``[cars.clock]``)."""
        return (t_car_s - self.clock_offset_s) / (1.0 + self.clock_drift_ppm * 1e-6)

    def _view_tick(self, t_k: float, rec: TickRecord) -> None:
        """rt_loop's view hook: the tick's state on the ROS 2 view (formation/ros2/view.py)."""
        self.ros_view.publish(self._true_time(t_k), rec.state, float(rec.u_applied[1]))

    def _actuate(self, t_k: float, rec: TickRecord) -> None:
        """rt_loop's actuation hook: the tick's command to the robot (formation/ros2/body.py)."""
        self.body.command(t_k, halted=self.car.diverged)

    def preroll_position(self, t_s: float) -> np.ndarray | None:
        """What the car publishes at pre-roll time ``t_s``: its straight pre-roll (a simulated
        body), or where its robot is (a ROS 2 body; None without fresh odometry)."""
        if self.body is None:
            return self.car.measured_position(t_s)
        pose = self.body.pose_at(t_s)
        return None if pose is None else np.array(pose[:2])

    def _engage_body(self) -> None:
        """t = 0 with a ROS 2 body: the car starts at rest where its robot is (the catch-up of
        `agents.car.Car.restart_at`), or, without fresh odometry, halts at its first tick."""
        pose = self.body.pose_at(0.0)
        if pose is None:
            self.car.start(0.0)
            return
        self.robot_plant.set_pose(*pose)  # type: ignore[union-attr]  # a ROS 2 body has one
        self.car.restart_at(0.0, *pose)
        log.info("car %s: engaging its robot at rest at (%.3f, %.3f, %.3f)", self.car_id, *pose)

    def _stop_body(self) -> None:
        """Zero Twists to the robot (every way out of the process); never raises."""
        if self.body is not None:
            try:
                self.body.stop(self.t_last)
            except Exception:  # noqa: BLE001 - on the way out
                log.exception("car %s: the zero Twist failed", self.car_id)

    def _declare_virtual(self) -> None:
        s, k = self.session, self.keys
        self.vpub = VirtualPublisher(s, k.pose(self.car_id), k.horizon(self.car_id))
        if self.cfg.role == "follower":
            pred = str(self.cfg.follows)
            imp_cfg = self.scenario.link_impairments()[(pred, self.car_id)]
            seed = int(self.scenario.link_seeds()[(pred, self.car_id)])
            self.inbox = VirtualInbox(
                s, k.horizon(pred), pred, LinkImpairment(imp_cfg, seed, record=False),
                float(imp_cfg.delay_s), alive=self._alive, wait_s=self.settings.virtual_wait_s,
            )

    def _alive(self) -> bool:
        """While a virtual car waits: keep reporting, honour stop messages and the supervisor."""
        now = time.monotonic()
        if now >= self._next_wait_report:
            self._next_wait_report = now + REPORT_S
            self._report(self.state)
            self._check_control()
            self._check_supervisor()
        return not self.stop.is_set()

    def _undeclare(self) -> None:
        """Undeclare whatever `_declare` got to (it may have failed half way)."""
        if getattr(self, "sender", None) is not None:
            self.sender.close()
        for name in ("ros_view", "ros_node", "pose_sub", "inbox", "vpub", "control", "watcher",
                     "pose_pub", "state_file", "bus_link"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.close()
        undeclare_quietly(*(getattr(self, n, None) for n in ("status_pub", "telemetry_pub",
                                                             "receipts", "token")))

    # ------------------------------------------------------------------ reporting
    def _report(self, state: str, final: bool = False, message: str = "") -> None:
        sub = self.pose_sub
        counters = sub.counters if sub is not None else None
        lat = self._latencies
        samples, lost, rejected = 0, 0, {}
        if counters is not None:
            samples, lost = counters.released, counters.dropped_by_impairment + counters.seq_gaps
            rejected = dict(counters.rejected)
        elif self.inbox is not None:
            samples, lost, rejected = self.inbox.released, self.inbox.dropped, self.inbox.rejected
            lat = self.inbox.take_latencies()
        report = CarReport(
            car=self.car_id,
            state=state,
            t_s=self.t_last if math.isfinite(self.t_last) else math.nan,
            error_m=self._last_error,
            mode=self._mode,
            samples=samples,
            lost=lost,
            rejected=dict(rejected),
            latency_p50_s=float(np.median(lat)) if lat else math.nan,
            stale_s=self.stale_ticks / self.sim.timing.control_rate_hz,
            guards=self.car.guards() if final else {},
            history_outcomes=self.car.history_outcomes() if final else {},
            chunks=dict(self.tables.seq) if final else {},
            runtime=self._runtime() if final else {},
            message=message,
        )
        self._latencies = []
        try:
            self.status_pub.put(encode_report(report))
        except Exception as exc:  # noqa: BLE001 - a report must never stop the car
            log.warning("status put failed: %s", exc)

    def _runtime(self) -> dict[str, float | str]:
        """The final report's ``runtime``: scheduling applied and the telemetry sender's counts."""
        d: dict[str, float | str] = {"scheduling": self.scheduling, **self.host_steal}
        sender = getattr(self, "sender", None)
        if sender is not None:
            d.update({f"telemetry_{k}": v for k, v in sender.counters.as_dict().items()})
        ledger = getattr(self, "ledger", None)
        if ledger is not None:
            d.update(ledger.counters())
        for part in (self.body, self.ros_view):
            if part is not None:
                d.update(part.counters())
        if self.car.diverged_reason:
            d["halted"] = self.car.diverged_reason
        return d

    def warm_up_telemetry(self) -> None:
        """One empty chunk per table before t = 0, so that the first-use costs of the put path
        (e.g. the route of a new key, tens of milliseconds) are not paid at the first flush.

        Sent after the start message (the recorder is subscribed), as chunk 0 of each table.
        """
        tables = [("cars", self.car.columns), ("timing", TIMING_COLUMNS)]
        if self.pose_sub is not None:
            tables.append(("links", LINK_COLUMNS))
        if self.body is not None:
            tables.append(("body", BODY_COLUMNS))
        for table, cols in tables:
            self._put_chunk(table, cols, np.zeros((0, len(cols))))
        self.sender.drain(WARM_UP_WAIT_S)

    def _flush(self, final: bool = False) -> None:
        t = self.tables
        if not (final or self.bus_link.settled()):  # link lost: keep the rows until it is back
            return
        self._resend()
        if t.cars:
            self._put_chunk("cars", self.car.columns, t.cars)
            t.cars = []
        if t.timing:
            self._put_chunk("timing", TIMING_COLUMNS, t.timing)
            t.timing = []
        if self.body is not None and self.body.rows:
            self._put_chunk("body", BODY_COLUMNS, self.body.take_rows())
        for source in (self.pose_sub, self.inbox):  # real time / virtual clock
            link = source.take_log(final=final) if source is not None else None
            if link is not None and len(link["seq"]):
                rows = np.column_stack([np.asarray(link[c], dtype=float) for c in LINK_COLUMNS])
                self._put_chunk("links", LINK_COLUMNS, rows)

    def _resend(self) -> None:
        """Apply the newest receipt; put again the chunks it still lacks
        (formation/process/delivery.py; the recorder drops duplicates)."""
        newest = None
        while (sample := self.receipts.try_recv()) is not None:
            newest = sample
        if newest is not None:
            receipt = decode_receipt(newest.payload.to_bytes())
            if isinstance(receipt, str) or receipt.car != self.car_id:
                self.rejected_receipts += 1
                if self.rejected_receipts == 1:  # counted always, logged once
                    log.warning("car %s: rejected a receipt (%s)", self.car_id,
                                receipt if isinstance(receipt, str) else f"for {receipt.car}")
            else:
                self.ledger.receive(receipt.tables, receipt.final)
        for item in self.ledger.due():
            self.sender.submit(*item)

    def _confirm_delivery(self) -> bool:
        """Repeat the final report until a receipt confirms it and every chunk this process
        made (`formation.process.delivery`). Gives up after FINAL_CONFIRM_S (STOP_CONFIRM_S
        after a stop request) without progress: a recorder that still confirms chunks, however
        far behind, is waited for. True when confirmed."""
        limit = STOP_CONFIRM_S if self.stop.is_set() else FINAL_CONFIRM_S
        deadline = time.monotonic() + limit
        base = self.restart.number * RESTART_SEQ_BASE
        next_report = 0.0
        held = self.ledger.held
        while True:
            self._resend()
            if self.ledger.confirmed(self.tables.seq, base):
                return True
            now = time.monotonic()
            if self.ledger.held < held:  # the recorder is catching up: wait on
                held, deadline = self.ledger.held, now + limit
            if now >= deadline:
                log.warning("car %s: the recorder confirmed nothing more for %.0f s; %d chunks "
                            "unconfirmed", self.car_id, limit, self.ledger.held)
                return False
            if now >= next_report:
                self._report("stopped", final=True)
                next_report = now + FINAL_REPORT_S
            time.sleep(0.01)

    def flush_tables(self) -> None:
        """Send the buffered rows as telemetry chunks (virtual clock)."""
        self._flush()

    def periodic(self, state: str, rec: TickRecord | None) -> None:
        """Virtual clock: report progress, check control messages and the supervisor."""
        self.state = state
        if rec is not None:
            self._mode = int(rec.out.mode)
            self._last_error = float(np.hypot(*(rec.y_meas - rec.out.ref_p)))
        self._report(state)
        self._check_control()
        self._check_supervisor()
        self._next_wait_report = time.monotonic() + REPORT_S

    def _put_chunk(self, table: str, cols: tuple[str, ...], rows: object) -> None:
        payload = encode_chunk(
            # cols: the table's declared column names:
            self.car_id, table, self.tables.seq[table], list(cols),  # type: ignore[arg-type]
            np.asarray(rows, dtype=float),
        )
        self.sender.submit(table, self.tables.seq[table], payload)
        self.tables.seq[table] += 1

    # ------------------------------------------------------------------ phases
    def _start_clock(self, c: Control) -> RunClock | None:
        """The run clock of a start message, or None (logged) if its epoch is implausible."""
        # a start message has an epoch (Control validates):
        epoch = float(c.epoch_unix_s)  # type: ignore[arg-type]
        ahead = epoch - time.time()
        if ahead > self.preroll_s + MAX_START_LEAD_S:
            log.warning("car %s: ignored a start whose epoch is %.1f s ahead (at most %.1f s "
                        "expected)", self.car_id, ahead, self.preroll_s + MAX_START_LEAD_S)
            self.ignored_starts += 1
            return None
        return RunClock(epoch, self.clock_offset_s, self.clock_drift_ppm)

    def _wait_for_start(self) -> RunClock | None:
        deadline = time.monotonic() + self.epoch_wait_s
        next_report = 0.0
        while not self.stop.is_set():
            for msg in self.control.drain():
                c = msg.message
                if c.run_id != self.run_id:
                    continue
                if c.kind == "stop":
                    return None
                if c.kind == "start" and c.epoch_unix_s is not None:
                    clock = self._start_clock(c)
                    if clock is not None:
                        return clock
            now = time.monotonic()
            if now >= deadline:
                raise TimeoutError(
                    f"car {self.car_id}: no start message within {self.epoch_wait_s:g} s"
                    + ("" if self.body is None or self.body.newest is not None else
                       f" (no odometry from its robot on {self.body.odom_sub.topic})"))
            if self.body is not None:  # ready once the robot's odometry flows
                self.body.take(-math.inf, record=False)
            if now >= next_report and (self.body is None or self.body.newest is not None):
                self._report("waiting")
                next_report = now + WAITING_REPORT_S
            self._check_supervisor()
            time.sleep(0.005)
        return None

    def _check_supervisor(self) -> None:
        """Stop when the launcher is gone (`bus.liveliness.SupervisorWatch` says how that is
        told apart from this process's own lost link, freeze or starvation)."""
        if self.supervisor is None:
            return
        why = self.supervisor.verdict()
        if why is not None:
            log.warning("car %s: the launcher is %s; stopping", self.car_id,
                        "cut off from the bus too long" if why == "cut off" else why)
            self.stop.set()

    def _check_control(self) -> None:
        for msg in self.control.drain():
            if msg.message.run_id == self.run_id and msg.message.kind == "stop":
                log.info("car %s: stop requested", self.car_id)
                self.stop.set()

    def receive(self, t_tick_s: float, t_arrival_s: float) -> None:
        """Take the bus's samples (stamped t_arrival_s); insert the copies due at t_tick_s. A
        ROS 2 body: its odometry too, and the tick's measured pose (or the car halts)."""
        body = self.body
        if body is not None:
            body.take(t_arrival_s)
            if self.car.started:
                why = body.measure(t_tick_s)
                if why is not None and not self.car.diverged:
                    log.error("car %s: halted at t = %.3f s: %s", self.car_id, t_tick_s, why)
                    self.car.halt(t_tick_s, why)
        sub = self.pose_sub
        if sub is None:
            self._write_state(t_tick_s)
            return
        self.t_last = t_tick_s
        if self.pred_watch is not None:
            self.pred_watch.check()
        self._write_state(t_tick_s)
        for r in sub.drain(t_tick_s, t_arrival_s):
            self.car.receive(PositionSample(r.seq, r.t_source_s, r.t_receive_s, r.x_m, r.y_m,
                                            r.pose.incarnation))
            self._latencies.append(r.t_receive_s - r.t_source_s)

    def _write_state(self, t_tick_s: float) -> None:
        """The car body's state, for a restart (formation/process/restart.py); every tick."""
        if self.state_file is not None and self.car.started:
            self.state_file.write(t_tick_s, self.car.plant.state.tolist())

    def publish_pose(self, t: float, y: np.ndarray) -> None:
        """Publish the measured position y (m) with source time t (s); never raises on the
        car's own state (a runaway position fails validation: not sent, counted, logged once)."""
        try:
            sample = PoseSample(car_id=self.car_id, incarnation=self.incarnation,
                                seq=self._pose_seq, t_source_s=t, x_m=float(y[0]),
                                y_m=float(y[1]))
        except ValueError as exc:
            self.poses_unpublishable = getattr(self, "poses_unpublishable", 0) + 1
            if self.poses_unpublishable == 1:
                log.error("%s: pose at t = %.3f s not publishable (%s); not sent, counted",
                          self.car_id, t, str(exc).splitlines()[0])
            return
        self.pose_pub.put(sample)
        self._pose_seq += 1

    def _finish(self) -> int:
        self._stop_body()  # the robot rests before anything else (its rows are flushed below)
        self.bus_link.wait_settled()  # not into a lost link (bus/liveliness.py)
        self._flush(final=True)
        self.sender.drain(FINAL_CONFIRM_S)  # every chunk put before the final report
        self._confirm_delivery()
        self.sender.close()
        return ExitCode.OK

    def _run_restarted(self) -> int:
        """A restarted process: ``formation.process.restart.run_restarted``."""

        epoch = self.restart.epoch_unix_s
        assert epoch is not None  # RestartArgs.of requires --epoch with --restart
        run_restarted(self, RunClock(float(epoch), self.clock_offset_s,
                                     self.clock_drift_ppm))
        return self._finish()

    def run(self) -> int:
        """Run the whole lifecycle; the exit code of the process."""
        try:
            self._declare()
        except Exception:
            log.exception("car %s: could not declare its bus entities", self.car_id)
            self._undeclare()
            raise
        try:
            if self.clock_mode == "real":
                warm_up(self.cfg, self.sim)
            freeze_startup(self.settings.rt_gc_freeze)
            if self.restart.number:
                return self._run_restarted()
            clock = self._wait_for_start()
            if clock is not None:
                self.epoch_unix_s = clock.epoch_unix_s
                for part in (self.body, self.ros_view):
                    if part is not None:
                        part.start(clock.epoch_unix_s)
            if clock is None:
                self._report("stopped", final=True, message="stopped before start")
                return ExitCode.OK
            if self.clock_mode == "virtual":
                # Start together, START_LEAD_S after the start message (subscriptions propagate).
                sleep_until(clock, self.stop, -self.preroll_s)
                self.state = "preroll"
                if not self.stop.is_set():
                    run_virtual(self)
            elif clock.now() >= 0.0:
                msg = f"car {self.car_id}: joined at t = {clock.now():.3f} s, after t = 0"
                log.error(msg)
                self._report("failed", final=True, message=msg)
                return ExitCode.JOINED_LATE
            else:
                self.state = "preroll"
                self.warm_up_telemetry()
                apply_car_scheduling(self)
                if preroll_realtime(self, clock) and not self.stop.is_set():
                    if self.body is not None:
                        self._engage_body()
                    run_realtime(self, clock)
            return self._finish()
        except Exception as exc:
            log.exception("car %s failed", self.car_id)
            self._stop_body()
            try:
                self._flush(final=True)
                self._report("failed", final=True, message=f"{type(exc).__name__}: {exc}")
            except Exception:  # noqa: BLE001 - already failing
                pass
            raise
        finally:
            self._stop_body()  # again: a stop on every way out (idempotent for the robot)
            self._undeclare()




__all__ = ["CarProcess", "TIMING_COLUMNS"]
