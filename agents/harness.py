"""The one-process simulation harness: every car a separate :class:`Car`, simulated time.

Cars exchange only :class:`PositionSample` objects, through links (``Link``: anything with
``decide(t_s) -> Sequence[float]``, the delays in s of the delivered copies, empty = dropped;
``bus.impairment.LinkImpairment`` is one, :class:`IdealLink` returns ``[0.0]``).

Schedule: ``agents.schedule`` (its one owner; the virtual clock runs the same): pre-roll publish
instants, then ticks t_k = k dt; at each event, cars in chain order (a predecessor before its
followers) take their due deliveries, tick, publish. Each car publishes its *measured* (noisy)
position; before t = 0 that is its straight pre-roll. Each published sample goes through the
link (src, dst) of every car that follows the source (``agents.schedule.LinkQueue``). So a
zero-delay sample taken at t_k reaches a follower's history at its tick t_k.

Initial states: ``CarConfig.initial`` when given, else docs/equations.md's offset rule from the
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

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from agents.car import FLAG_COLUMNS, Car, telemetry_columns
from agents.computer_faults import ComputerFault, Computers
from agents.config import CarConfig, InitialState, SimConfig, TimingConfig, preroll_s
from agents.formation_graph import FormationGraph
from agents.plant import sensor_rng
from agents.references import make_reference
from agents.schedule import LinkQueue, Schedule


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
        Per car, its telemetry columns (``agents.car.telemetry_columns``), one row per tick.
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
             faults: Sequence[ComputerFault] = (), truth: bool = True) -> SimResult:
    """Run a whole formation in simulated time.

    Parameters
    ----------
    cfg : SimConfig
        Cars, reference, timing and master seed.
    links : mapping (src_id, dst_id) -> Link, optional
        Link of each (predecessor, follower) pair; missing pairs get an :class:`IdealLink`.
    faults : computer faults (kill, pause, restart; ``agents/computer_faults.py``). A car
        whose computer is down has no telemetry rows for those ticks.
    truth : record, beside a GPI observer's estimates, their true values (``*_true`` columns,
        ``agents/laws/gpi_truth.py``); False: the columns a real-clock car process writes.

    Returns
    -------
    SimResult
    """
    tm = cfg.timing  # checked by its declaration (agents.config.TimingConfig)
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
        cars.append(Car(c, reference if c.role == "leader" else None, sensor_rng(cfg, c.car_id),
                        truth))
    by_id = {car.car_id: car for car in cars}
    followers_of: dict[str, list[str]] = {car.car_id: [] for car in cars}
    for car in cars:
        if not car.is_leader:
            followers_of[str(car.cfg.follows)].append(car.car_id)  # a follower's is set
    link_objs: dict[tuple[str, str], Link] = {}
    queues: dict[tuple[str, str], LinkQueue] = {}
    incoming: dict[str, LinkQueue] = {}  # each follower has one predecessor, so one link in
    for src, dsts in followers_of.items():
        for dst in dsts:
            link_objs[(src, dst)] = links.get((src, dst), IdealLink())
            queues[(src, dst)] = incoming[dst] = LinkQueue()
    seqs = {car.car_id: 0 for car in cars}
    computers = Computers(faults, followers_of, lambda cid: Car(
        (c := next(c for c in cfg.cars if c.car_id == cid)),
        reference if c.role == "leader" else None, sensor_rng(cfg, cid), truth)) if faults else None
    incarnation = computers.incarnation if computers is not None else {}

    def publish(src: Car, t_src: float, y: np.ndarray) -> None:
        seq = seqs[src.car_id]
        seqs[src.car_id] = seq + 1
        for dst in followers_of[src.car_id]:
            key = (src.car_id, dst)
            try:
                queues[key].send(seq, t_src, float(y[0]), float(y[1]),
                                 list(link_objs[key].decide(t_src)),
                                 incarnation.get(src.car_id, 0))
            except ValueError as exc:
                raise ValueError(f"link {key}: {exc}") from None

    def deliver(car: Car, t_now: float) -> None:
        queue = incoming.get(car.car_id)
        if queue is not None:
            queue.deliver(t_now, car)

    sched = Schedule.of(tm, preroll)
    for _, t_src in sched.preroll():  # pre-roll publications (t < 0), interleaved across cars
        for car in cars:
            deliver(car, t_src)
            publish(car, t_src, car.measured_position(t_src))
    for car in cars:
        car.start(0.0)

    columns = {c.car_id: telemetry_columns(c, truth) for c in cfg.cars}
    rows = {car.car_id: np.empty((sched.n_ticks, len(columns[car.car_id]))) for car in cars}
    dt, substeps = sched.dt, int(tm.rk4_substeps)
    kept = {car.car_id: np.ones(sched.n_ticks, dtype=bool) for car in cars}
    for k, t, next_pub in sched.ticks():
        if computers is not None:
            for cid in computers.update(t, cars):  # a restart: new computer, new sequence
                seqs[cid] = 0
                if cid in incoming:
                    incoming[cid].clear()  # the new process subscribes anew
                by_id[cid] = next(c for c in cars if c.car_id == cid)
        for car in cars:
            if computers is not None and not computers.running(car.car_id):
                kept[car.car_id][k] = False
                continue
            deliver(car, t)
            rec = car.tick(t, dt, substeps)
            rows[car.car_id][k] = rec.row()
            if next_pub is not None:
                publish(car, t, rec.y_meas)

    telemetry = {
        cid: {name: arr[kept[cid], i] for i, name in enumerate(columns[cid])}
        for cid, arr in rows.items()
    }
    for table in telemetry.values():
        for name in FLAG_COLUMNS:
            table[name] = table[name].astype(np.int64)
    ordered = {c.car_id: telemetry[c.car_id] for c in cfg.cars}
    return SimResult(
        config=cfg,
        telemetry=ordered,
        links={key: q.log.table() for key, q in queues.items()},
        guards={c.car_id: by_id[c.car_id].guards() for c in cfg.cars},
        history_outcomes={c.car_id: by_id[c.car_id].history_outcomes() for c in cfg.cars},
    )


def default_paper_config(**timing: Any) -> SimConfig:
    """The paper's scenario (docs/equations.md): paper_blend, leader (2.3, -0.3, pi/2 - 0.3, 0.4),
    one follower by the offset rule, T = 0.5 s, 40 s, 1 kHz control, 100 Hz publish.

    Parameters
    ----------
    **timing
        ``TimingConfig`` overrides (e.g. ``duration_s=20.0``).
    """

    leader = CarConfig(
        car_id="leader", role="leader",
        initial=InitialState(2.3, -0.3, math.pi / 2 - 0.3, 0.4),
    )
    follower = CarConfig(car_id="f1", role="follower", follows="leader", delay_s=0.5)
    return SimConfig(cars=(leader, follower), timing=TimingConfig(**timing))
