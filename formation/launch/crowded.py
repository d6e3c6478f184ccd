"""Real-time runs of more cars than the CPUs carry ("crowded"): bus topology, lease, router.

A run is *crowded* when its cars do not fit the CPUs they may use: exactly when
`formation.process.rt_loop.auto_fifo` keeps them time-shared (more than ``AUTO_CARS_PER_CPU`` cars
per CPU, or a CPU need above ``AUTO_CPU_SHARE`` of them), e.g. chain20 (21 cars), a 10-follower
chain on 2 CPUs, or 8 cars at 1 kHz; the paper pair and chain5 at 1 kHz are not. For a crowded
real-time run on the launcher's embedded router, `bus_plan` changes two things, and only these:

1. **The lease is ``CROWDED_LEASE_MS`` (10 s, Zenoh's own default) in every process of the run**
   (the children's ``FORMATION_ZENOH_LEASE_MS``, the same for the router). A session starved of
   CPU for a whole lease loses its links: its liveliness tokens vanish (followers rest, cars stop
   with "the launcher is gone") and reliable data in flight on the link is lost. The lease must
   therefore exceed the longest stall a time-shared session can see in a run still worth
   finishing. The real-time verdict (`formation.analysis.realtime`) already fails a run whose
   lag exceeds ``LAG_BOUND_S`` (50 ms), and the stalls of an overloaded chain20 stay well below
   a second, so 10 s keeps a wide margin over them while a run whose cars truly stop still ends
   (the launcher's overdue check).
   What the longer lease does not change: a killed process's token vanishes when the kernel
   closes its sockets (tens of ms), and a router killed in client mode closes its sockets too.
   A *frozen* (SIGSTOP) car is seen by liveliness only after the lease (about 8.6 s instead of
   0.9 s); its followers notice it first through the stale policy.
2. **The router's threads run at SCHED_FIFO one above the cars' priority** (`router_priority`:
   the auto priority + 1, or an explicit ``FORMATION_RT_PRIORITY`` + 1, so that cars a user put
   at FIFO never starve the router) where the system permits it, so the launcher's liveliness
   token, the cars' status and the rendezvous of a restarted car are never queued behind a car's
   tick. The launcher's own Python thread stays time-shared. ``FORMATION_RT_PRIORITY=off`` keeps
   the router time-shared too.

3. **A virtual-clock run gets the same lease** (any number of cars; the router is unchanged).
   It runs as fast as the CPUs allow, so it is always saturated, and with the 1 s lease a starved
   client would lose its link and with it samples, which the virtual clock cannot replay
   deterministically. Its bad stops do not use the lease: a dead car's sockets close, and a hung
   predecessor fails the run after ``FORMATION_VIRTUAL_WAIT_S``.

A scenario ``[bus] lease_ms`` or ``FORMATION_ZENOH_LEASE_MS`` set by the user wins over (1), (3).
Runs that are not crowded and runs on external routers are unchanged.

The cars stay peers of one another (gossip through the router), not clients of the router: as
clients the router would relay every sample, costing about as much CPU in all, and the cars would
lose their whole bus with the launcher, so they could no longer tell a dead launcher from a lost
router (`bus.liveliness`).
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass

from bus.config import BusSettings
from bus.session import router_settings
from formation.process.rt_loop import AUTO_PRIORITY, auto_fifo
from formation.settings import Settings

log = logging.getLogger("formation.launch.launcher")

CROWDED_LEASE_MS = 10_000  # transport lease of every process of a crowded or virtual run, ms


def usable_cpus(settings: Settings) -> int:
    """The CPUs the cars may run on, at least 1: ``FORMATION_RT_CPUS`` where it is set (each
    car narrows its affinity to it, `formation.process.rt_loop.apply_rt_options`), else this
    process's affinity (cpusets), which the cars inherit."""
    ids = settings.rt_cpus
    return len(ids) if ids is not None else (len(os.sched_getaffinity(0)) or 1)


def is_crowded(n_cars: int, rate_hz: float, cpus: int) -> bool:
    """The cars do not fit `cpus` CPUs: exactly when `formation.process.rt_loop.auto_fifo` keeps
    them time-shared (more than ``AUTO_CARS_PER_CPU`` per CPU, or more CPU than
    ``AUTO_CPU_SHARE`` of them at ``rate_hz``), so that a run of too many cars and one of too fast
    cars get the same protection."""
    return not auto_fifo(n_cars, rate_hz, cpus)[0]


@dataclass(frozen=True)
class BusPlan:
    """How the launcher's embedded bus is set up for one run (module docstring).

    Attributes
    ----------
    crowded : the run is crowded (the two changes apply).
    lease_ms : the lease set in every process; None: each process's own settings.
    router_priority : SCHED_FIFO priority asked for the router's threads; None: time-shared.
    why : one line for the launcher's output.
    """

    crowded: bool
    lease_ms: int | None = None
    router_priority: int | None = None
    why: str = ""

    def router_settings(self) -> BusSettings:
        """The embedded router's settings (its lease is the cars' lease)."""
        return router_settings() if self.lease_ms is None else router_settings(
            lease_ms=self.lease_ms)


def bus_plan(n_cars: int, rate_hz: float, clock: str, lease_named: bool, settings: Settings,
             cpus: int | None = None) -> BusPlan:
    """The plan of a run of ``n_cars`` cars at ``rate_hz`` on the embedded router (module
    docstring).

    ``clock``: "real" or "virtual"; ``lease_named``: the scenario's ``[bus]`` names lease_ms;
    ``settings``: the launcher's (the lease, priority and CPUs its user set); ``cpus``: the CPUs
    the cars may use (default `usable_cpus`). The launcher gives `BusPlan.lease_ms`, when set, to
    every child as its ``FORMATION_ZENOH_LEASE_MS``.
    """
    named = lease_named or settings.zenoh_lease_ms is not None
    lease = None if named else CROWDED_LEASE_MS
    lease_text = "as configured" if lease is None else f"{lease / 1000:g} s"
    if clock == "virtual":  # 3. every virtual run saturates the CPUs
        return BusPlan(crowded=False, lease_ms=lease, why=f"virtual clock: lease {lease_text}")
    cpus = cpus or usable_cpus(settings)
    if clock != "real" or not is_crowded(n_cars, rate_hz, cpus):
        return BusPlan(crowded=False)
    asked = settings.rt_priority
    prio = None if asked == "off" else router_priority(asked)
    why = (f"{n_cars} cars at {rate_hz:g} Hz do not fit {cpus} CPUs "
           f"({auto_fifo(n_cars, rate_hz, cpus)[1]}): lease {lease_text}, router "
           f"{f'SCHED_FIFO {prio} where permitted' if prio else 'time-shared'}")
    return BusPlan(crowded=True, lease_ms=lease, router_priority=prio, why=why)


def router_priority(cars: int | str) -> int:
    """The router's SCHED_FIFO priority: one above the cars' (``cars``: their explicit
    ``FORMATION_RT_PRIORITY``, or "auto" for ``AUTO_PRIORITY``), at most 99."""
    return min(99, (AUTO_PRIORITY if cars == "auto" else int(cars)) + 1)


def raise_router_threads(priority: int | None) -> str:
    """SCHED_FIFO ``priority`` for every thread of this process but the calling one; what happened.

    Called by the launcher right after its router session opened: the other threads are the
    router's (Zenoh's runtime), and the ones they start later inherit the policy. A refusal by
    the system leaves them time-shared (logged, not an error).
    """
    if priority is None:
        return "router time-shared"
    me = threading.get_native_id()
    param = os.sched_param(priority)
    raised = 0
    try:
        for name in os.listdir("/proc/self/task"):
            tid = int(name)
            if tid == me:
                continue
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
                raised += 1
            except ProcessLookupError:  # a thread that has just ended
                continue
    except OSError as exc:
        log.info("router threads: SCHED_FIFO refused by the system: %s (time-shared)", exc)
        return f"router time-shared (SCHED_FIFO refused: {exc.strerror or exc})"
    return f"router SCHED_FIFO {priority} ({raised} threads)"
