"""The one-process simulation harness: every car a separate :class:`Car`, simulated time.

Cars exchange only :class:`PositionSample` objects, through links (``Link``: anything with
``decide(t_s) -> Sequence[float]``, the delays in s of the delivered copies, empty = dropped;
``bus.impairment.LinkImpairment`` is one, :class:`IdealLink` returns ``[0.0]``).

Schedule (control period dt = 1 / control_rate_hz, ticks t_k = k dt, k = 0..N-1,
N = round(duration_s * control_rate_hz)):

- Publishing: every car publishes its *measured* (noisy) position at the publish instants
  t_j = j / publish_rate_hz from the first one >= -preroll_s to the end; the source time is the
  sampling time. Before t = 0 the position is the car's straight pre-roll; from t = 0 on, a
  publish instant is served by the first control tick at or after it (t_source = that tick's
  time, the tick's own measurement), so on a tick grid that contains the publish grid the
  instants are exact.
- Delivery: each published sample goes through the link (src, dst) of every car that follows
  the source; a copy with delay d is due at t_source + d. A follower inserts every due copy
  (due time <= its tick time) before its tick, with t_receive_s = the due time.
- Order within a tick: cars in chain order (a predecessor before its followers): deliver due
  samples, tick, publish. So a zero-delay sample taken at t_k reaches a follower's history at
  its tick t_k.

Initial states: ``CarConfig.initial`` when given, else the design notes' offset rule from the
predecessor's resolved initial state, with k the car's depth in the chain (leader 0); the graph
(exactly one leader, order, depth, offset rule) is ``agents.formation_graph``. Several
followers of the same car at the same depth get the same offset-rule start (give ``initial``
explicitly to separate them).

Randomness: each car draws its sensor noise from `agents.plant.sensor_rng` (seeded by the master
seed, the car's seed and its index in ``SimConfig.cars``; the car process uses the same); links
carry their own seeds. The result is deterministic from the seeds.

Pre-roll: ``TimingConfig.preroll_s`` or, when None, max T + max half_window_s + 0.25 s.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from agents.car import TELEMETRY_COLUMNS, Car
from agents.computer_faults import ComputerFault, Computers
from agents.config import CarConfig, SimConfig, preroll_s
from agents.delayed_reference import PositionSample
from agents.formation_graph import FormationGraph
from agents.plant import sensor_rng
from agents.references import make_reference
from linklog import LinkLog


class Link(Protocol):
    """One directed link: the fate of each published sample."""

    def decide(self, t_s: float) -> Sequence[float]:
        """Delays (s) of the delivered copies of a sample handed over at t_s; empty = dropped."""
        ...


class IdealLink:
    """Every sample delivered once, with zero delay."""

    def decide(self, t_s: float) -> Sequence[float]:
        """Always ``[0.0]``."""
        return [0.0]


@dataclass(frozen=True, slots=True)
class SimResult:
    """Tables of one simulation (docs/architecture.md, "Data formats").

    Attributes
    ----------
    config : SimConfig
        The configuration with every car's initial state resolved.
    telemetry : dict[str, dict[str, np.ndarray]]
        Per car, the telemetry columns (``agents.car.TELEMETRY_COLUMNS``), one row per tick.
    links : dict[tuple[str, str], dict[str, np.ndarray]]
        Per (src, dst), one row per published sample (plus one per duplicate copy).
    guards : dict[str, dict[str, int]]
    history_outcomes : dict[str, dict[str, int]]
    """

    config: SimConfig
    telemetry: dict[str, dict[str, np.ndarray]]
    links: dict[tuple[str, str], dict[str, np.ndarray]]
    guards: dict[str, dict[str, int]]
    history_outcomes: dict[str, dict[str, int]]


def chain_order(cars: Sequence[CarConfig]) -> tuple[list[int], dict[str, int]]:
    """Indices of the cars in chain order (``agents.formation_graph``) and each car's depth.

    Raises
    ------
    agents.formation_graph.FormationError
        (a ValueError) Duplicate ids, not exactly one leader, a follower of an unknown car, a
        leader with ``follows``, or a cycle.
    """
    graph = FormationGraph.of(cars)
    index = {c.car_id: i for i, c in enumerate(cars)}
    return [index[cid] for cid in graph.order], dict(graph.depth)


def resolve_initial_states(cfg: SimConfig) -> SimConfig:
    """``cfg`` with every car's ``initial`` given (offset rule along the chain where None)."""
    graph = FormationGraph.of(cfg.cars)
    initials = graph.resolve_initials(
        {c.car_id: c.initial for c in cfg.cars}, {c.car_id: c.delay_s for c in cfg.cars}
    )
    return replace(cfg, cars=tuple(replace(c, initial=initials[c.car_id]) for c in cfg.cars))


def default_preroll_s(cfg: SimConfig) -> float:
    """Pre-roll length, s (`agents.config.preroll_s`, which owns the rule)."""
    return preroll_s(cfg)


def simulate(cfg: SimConfig, links: Mapping[tuple[str, str], Link] | None = None,
             faults: Sequence[ComputerFault] = ()) -> SimResult:
    """Run a whole formation in simulated time.

    Parameters
    ----------
    cfg : SimConfig
        Cars, reference, timing and master seed.
    links : mapping (src_id, dst_id) -> Link, optional
        Link of each (predecessor, follower) pair; missing pairs get an :class:`IdealLink`.
    faults : computer faults (kill, pause, restart; ``agents/computer_faults.py``). A car
        whose computer is down has no telemetry rows for those ticks.

    Returns
    -------
    SimResult
    """
    tm = cfg.timing
    for name, val in (("duration_s", tm.duration_s), ("control_rate_hz", tm.control_rate_hz),
                      ("publish_rate_hz", tm.publish_rate_hz)):
        if not (math.isfinite(val) and val > 0.0):
            raise ValueError(f"TimingConfig.{name} must be finite and > 0, got {val!r}")
    if int(tm.rk4_substeps) != tm.rk4_substeps or tm.rk4_substeps < 1:
        raise ValueError(
            f"TimingConfig.rk4_substeps must be an integer >= 1, got {tm.rk4_substeps!r}"
        )
    cfg = resolve_initial_states(cfg)
    order, _ = chain_order(cfg.cars)
    links = dict(links or {})
    known = {(c.follows, c.car_id) for c in cfg.cars if c.role == "follower"}
    for key in links:
        if key not in known:
            raise ValueError(f"link {key} is not a (predecessor, follower) pair of the formation")
    preroll = preroll_s(cfg)
    if not (math.isfinite(preroll) and preroll >= 0.0):
        raise ValueError(f"TimingConfig.preroll_s must be finite and >= 0, got {preroll!r}")

    reference = make_reference(cfg.reference)
    cars: list[Car] = []
    for i in order:
        c = cfg.cars[i]
        cars.append(Car(c, reference if c.role == "leader" else None, sensor_rng(cfg, c.car_id)))
    by_id = {car.car_id: car for car in cars}
    followers_of: dict[str, list[str]] = {car.car_id: [] for car in cars}
    for car in cars:
        if not car.is_leader:
            followers_of[car.cfg.follows].append(car.car_id)  # type: ignore[index]
    link_objs: dict[tuple[str, str], Link] = {}
    logs: dict[tuple[str, str], LinkLog] = {}
    for src, dsts in followers_of.items():
        for dst in dsts:
            link_objs[(src, dst)] = links.get((src, dst), IdealLink())
            logs[(src, dst)] = LinkLog()
    # Per destination: heap of (due time, tiebreak, sample, link key, row).
    inbox: dict[str, list[tuple[float, int, PositionSample, tuple[str, str], int]]] = {
        car.car_id: [] for car in cars
    }
    seqs = {car.car_id: 0 for car in cars}
    computers = Computers(faults, followers_of, lambda cid: Car(
        next(c for c in cfg.cars if c.car_id == cid), None, sensor_rng(cfg, cid))) if faults \
        else None
    incarnation = computers.incarnation if computers is not None else {}
    counter = [0]

    def publish(src: Car, t_src: float, y: np.ndarray) -> None:
        seq = seqs[src.car_id]
        seqs[src.car_id] = seq + 1
        for dst in followers_of[src.car_id]:
            key = (src.car_id, dst)
            log = logs[key]
            delays = list(link_objs[key].decide(t_src))
            if not delays:
                log.add(seq, t_src, t_src, math.nan, dropped=True)
                continue
            for n, d in enumerate(delays):
                d = float(d)
                if not (math.isfinite(d) and d >= 0.0):
                    raise ValueError(f"link {key} returned an invalid delay {d!r}")
                row = log.add(seq, t_src, t_src, d, duplicate=n > 0)
                due = t_src + d
                inc = incarnation.get(src.car_id, 0)  # > 0 after a restart only
                sample = PositionSample(seq, t_src, due, float(y[0]), float(y[1]),
                                        *((inc,) if inc else ()))
                counter[0] += 1
                heapq.heappush(inbox[dst], (due, counter[0], sample, key, row))

    def deliver(car: Car, t_now: float) -> None:
        box = inbox[car.car_id]
        while box and box[0][0] <= t_now + 1e-12:
            due, _, sample, key, row = heapq.heappop(box)
            car.receive(sample)
            logs[key].received(row, due)

    f_pub = float(tm.publish_rate_hz)
    dt = 1.0 / float(tm.control_rate_hz)
    n_ticks = int(round(tm.duration_s * tm.control_rate_hz))
    # Pre-roll publications (t < 0), interleaved in time across cars.
    j0 = int(math.ceil(-preroll * f_pub - 1e-9))
    for j in range(j0, 0):
        t_src = j / f_pub
        for car in cars:
            deliver(car, t_src)
            publish(car, t_src, car.measured_position(t_src))
    for car in cars:
        car.start(0.0)

    ncol = len(TELEMETRY_COLUMNS)
    rows = {car.car_id: np.empty((n_ticks, ncol)) for car in cars}
    next_pub = 0  # index j of the next publish instant j / f_pub
    substeps = int(tm.rk4_substeps)
    kept = {car.car_id: np.ones(n_ticks, dtype=bool) for car in cars}
    for k in range(n_ticks):
        t = k * dt
        due_pub = next_pub / f_pub <= t + 1e-9
        if computers is not None:
            for cid in computers.update(t, cars):  # a restart: new computer, new sequence
                seqs[cid] = 0
                inbox[cid].clear()  # the new process subscribes anew
                by_id[cid] = next(c for c in cars if c.car_id == cid)
        for car in cars:
            if computers is not None and not computers.running(car.car_id):
                kept[car.car_id][k] = False
                continue
            deliver(car, t)
            rec = car.tick(t, dt, substeps)
            rows[car.car_id][k] = rec.row()
            if due_pub:
                publish(car, t, rec.y_meas)
        if due_pub:
            next_pub = int(math.floor(t * f_pub + 1e-9)) + 1

    telemetry = {
        cid: {name: arr[kept[cid], i] for i, name in enumerate(TELEMETRY_COLUMNS)}
        for cid, arr in rows.items()
    }
    for table in telemetry.values():
        for name in ("mode", "stale", "guard_s_min", "guard_reversal", "guard_saturation"):
            table[name] = table[name].astype(np.int64)
    ordered = {c.car_id: telemetry[c.car_id] for c in cfg.cars}
    return SimResult(
        config=cfg,
        telemetry=ordered,
        links={key: log.table() for key, log in logs.items()},
        guards={c.car_id: by_id[c.car_id].guards() for c in cfg.cars},
        history_outcomes={c.car_id: by_id[c.car_id].history_outcomes() for c in cfg.cars},
    )


def default_paper_config(**timing: float) -> SimConfig:
    """The paper's scenario (design notes): paper_blend, leader (2.3, -0.3, pi/2 - 0.3, 0.4),
    one follower by the offset rule, T = 0.5 s, 40 s, 1 kHz control, 100 Hz publish.

    Parameters
    ----------
    **timing
        ``TimingConfig`` overrides (e.g. ``duration_s=20.0``).
    """
    from agents.config import InitialState, TimingConfig

    leader = CarConfig(
        car_id="leader", role="leader",
        initial=InitialState(2.3, -0.3, math.pi / 2 - 0.3, 0.4),
    )
    follower = CarConfig(car_id="f1", role="follower", follows="leader", delay_s=0.5)
    return SimConfig(cars=(leader, follower), timing=TimingConfig(**timing))
