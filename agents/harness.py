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

Memory: each car's telemetry rows are written into fixed blocks of :data:`CHUNK_ROWS` rows as
the run goes (nothing is allocated for ticks not yet run). With a ``sink``
(:class:`TableSink`) every full block, and every link table's settled rows, go to the sink and
are not kept: memory is then bounded by the chain's size, not by the run's length. Without one
the whole run's tables are kept for the ``SimResult``; a run whose tables could not fit in this
machine's memory is refused before it starts (:func:`check_memory`), with the size it would need.
"""

from __future__ import annotations

import math
import os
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


class TableSink(Protocol):
    """Where a streaming run's tables go, block by block, in run order.

    ``telemetry(car_id, block)`` gets the next rows of one car's telemetry (columns of
    ``agents.car.telemetry_columns``, flag columns int64); ``link((src, dst), block)`` the next
    rows of one link table (``linklog.LINK_COLUMNS``). A block may have zero rows.
    """

    def telemetry(self, car_id: str, block: dict[str, np.ndarray]) -> None:
        """The next rows of car ``car_id``'s telemetry table."""

    def link(self, key: tuple[str, str], block: dict[str, np.ndarray]) -> None:
        """The next rows of link ``key``'s table."""


CHUNK_ROWS = 4096  # telemetry rows per block (4 s at 1 kHz)
_ROW_BYTES = 8  # float64


class _Rows:
    """One car's telemetry rows, written into blocks of ``CHUNK_ROWS`` as ticks run.

    A kept block is stored as its columns (``keep``), so that :meth:`table` joins each column
    and frees its pieces before the next: assembling the table costs one column more than the
    rows themselves, not a second copy of the whole table.
    """

    __slots__ = ("columns", "_pieces", "_block", "_n")

    def __init__(self, columns: tuple[str, ...]) -> None:
        self.columns = columns
        self._pieces: list[list[np.ndarray]] = [[] for _ in columns]
        self._block = np.empty((CHUNK_ROWS, len(columns)))
        self._n = 0

    def append(self, row: tuple[float, ...]) -> np.ndarray | None:
        """Write one row; the block it completed (then a new one is started), else None."""
        self._block[self._n] = row
        self._n += 1
        if self._n < CHUNK_ROWS:
            return None
        full = self._block
        self._block = np.empty((CHUNK_ROWS, len(self.columns)))
        self._n = 0
        return full

    def keep(self, block: np.ndarray) -> None:
        """Keep a completed block for :meth:`table`, column by column."""
        for i, pieces in enumerate(self._pieces):
            pieces.append(block[:, i].copy())

    def tail(self) -> np.ndarray:
        """The rows of the block in progress (a view)."""
        return self._block[: self._n]

    def table(self) -> dict[str, np.ndarray]:
        """Every kept block and the block in progress, as one table of columns."""
        tail = self.tail()
        table = {}
        for i, name in enumerate(self.columns):
            pieces = self._pieces[i]
            pieces.append(tail[:, i])
            table[name] = np.concatenate(pieces)
            self._pieces[i] = []  # this column's pieces are freed before the next is joined
        for name in FLAG_COLUMNS:
            table[name] = table[name].astype(np.int64)
        return table


def as_table(columns: Sequence[str], blocks: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    """Telemetry columns (contiguous, flag columns int64) from row blocks of shape (n, ncol)."""
    table = {name: np.concatenate([b[:, i] for b in blocks]) for i, name in enumerate(columns)}
    for name in FLAG_COLUMNS:
        table[name] = table[name].astype(np.int64)
    return table


def table_bytes(cfg: SimConfig, truth: bool = True) -> int:
    """Bytes of the telemetry tables a whole run of ``cfg`` keeps in memory (float64 rows;
    ``truth``: with the observers' truth columns, as :func:`simulate`)."""
    n_ticks = round(cfg.timing.duration_s * cfg.timing.control_rate_hz)
    ncols = sum(len(telemetry_columns(c, truth)) for c in cfg.cars)
    return int(n_ticks) * ncols * _ROW_BYTES


def _physical_memory_bytes() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # not on this platform
        return None


def check_memory(cfg: SimConfig, truth: bool = True) -> None:
    """ValueError, before anything runs, when the whole run's telemetry (kept for the
    ``SimResult``: no sink) would exceed this machine's physical memory; it names the size."""
    need = table_bytes(cfg, truth)
    have = _physical_memory_bytes()
    if have is not None and need > have:
        raise ValueError(
            f"a {cfg.timing.duration_s:g} s run of {len(cfg.cars)} cars at "
            f"{cfg.timing.control_rate_hz:g} Hz keeps {_size(need)} of telemetry in memory, "
            f"more than this machine's {_size(have)}: shorten duration_s, or stream the tables "
            "(agents.harness.simulate's sink)")


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000.0:
            return f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n:.3g} EB"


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
             faults: Sequence[ComputerFault] = (), sink: TableSink | None = None,
             truth: bool = True) -> SimResult:
    """Run a whole formation in simulated time.

    Parameters
    ----------
    cfg : SimConfig
        Cars, reference, timing and master seed.
    links : mapping (src_id, dst_id) -> Link, optional
        Link of each (predecessor, follower) pair; missing pairs get an :class:`IdealLink`.
    faults : computer faults (kill, pause, restart; ``agents/computer_faults.py``). A car
        whose computer is down has no telemetry rows for those ticks.
    sink : TableSink, optional
        Takes the tables block by block as the run goes (the module docstring, "Memory"); the
        ``SimResult``'s ``telemetry`` and ``links`` are then empty dicts.
    truth : record, beside a GPI observer's estimates, their true values (``*_true`` columns,
        ``agents/laws/gpi_truth.py``); False: the columns a real-clock car process writes.

    Returns
    -------
    SimResult

    Raises
    ------
    ValueError
        Bad links or pre-roll; without a sink, a run whose tables exceed the machine's memory
        (:func:`check_memory`).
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
    if sink is None:
        check_memory(cfg, truth)

    reference = make_reference(cfg.reference)
    cars: list[Car] = []
    for i in order:
        c = cfg.cars[i]
        cars.append(Car(c, reference if c.role == "leader" else None, sensor_rng(cfg, c.car_id),
                        truth=truth))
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
        reference if c.role == "leader" else None, sensor_rng(cfg, cid),
        truth=truth)) if faults else None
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

    rows = {car.car_id: _Rows(telemetry_columns(car.cfg, truth)) for car in cars}
    dt, substeps = sched.dt, int(tm.rk4_substeps)
    for _, t, next_pub in sched.ticks():
        if computers is not None:
            for cid in computers.update(t, cars):  # a restart: new computer, new sequence
                seqs[cid] = 0
                if cid in incoming:
                    incoming[cid].clear()  # the new process subscribes anew
                by_id[cid] = next(c for c in cars if c.car_id == cid)
        streamed = False
        for car in cars:
            if computers is not None and not computers.running(car.car_id):
                continue  # no row while the computer is down
            deliver(car, t)
            rec = car.tick(t, dt, substeps)
            r = rows[car.car_id]
            full = r.append(rec.row())
            if full is not None:
                if sink is None:
                    r.keep(full)
                else:
                    sink.telemetry(car.car_id, as_table(r.columns, [full]))
                    streamed = True
            if next_pub is not None:
                publish(car, t, rec.y_meas)
        if streamed and sink is not None:
            for key, q in queues.items():
                sink.link(key, q.take_settled())

    guards = {c.car_id: by_id[c.car_id].guards() for c in cfg.cars}
    history = {c.car_id: by_id[c.car_id].history_outcomes() for c in cfg.cars}
    if sink is not None:
        for c in cfg.cars:
            r = rows[c.car_id]
            sink.telemetry(c.car_id, as_table(r.columns, [r.tail()]))
        for key, q in queues.items():
            sink.link(key, q.take_settled(final=True))
        return SimResult(config=cfg, telemetry={}, links={}, guards=guards,
                         history_outcomes=history)
    return SimResult(
        config=cfg,
        telemetry={c.car_id: rows[c.car_id].table() for c in cfg.cars},
        links={key: q.log.table() for key, q in queues.items()},
        guards=guards,
        history_outcomes=history,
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
