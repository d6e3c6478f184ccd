"""Real-time runs of more cars than the CPUs carry ("crowded"): bus topology, lease, router.

A run is *crowded* when it has more than ``AUTO_CARS_PER_CPU`` cars per usable CPU
(`formation.rt_loop`: the same bound that keeps such cars time-shared), e.g. chain20 (21 cars)
or a 10-follower chain on 2 CPUs; the paper pair and chain5 are not. For a crowded real-time run
on the launcher's embedded router, `bus_plan` changes two things, and only these:

1. **The lease is ``CROWDED_LEASE_MS`` (10 s, Zenoh's own default) in every process of the run**
   (``FORMATION_ZENOH_LEASE_MS`` in the children's environment, the same for the router).
   A session starved of CPU for a whole lease loses its links: its liveliness tokens vanish
   (followers rest, cars stop with "the launcher is gone") and reliable data in flight on the
   link is lost. With the project's 1 s lease (`bus.config`) that is what ended chain20 at 100
   and 250 Hz (last round: lags up to 0.6 s, every car stopping at t = 1.3 s or F1 losing L at
   25.9 s). Derivation: the lease must exceed the longest stall a time-shared session can see in
   a run still worth finishing; the real-time verdict (`formation.realtime`) already fails a run
   whose lag exceeds ``LAG_BOUND_S`` (50 ms), and the stalls measured in overloaded chain20 runs
   stayed under 0.6 s, so 10 s keeps a factor > 10 over them while a run whose cars truly stop
   still ends (the launcher's overdue check).
   What the longer lease does not change: a killed process's token vanishes when the kernel
   closes its sockets (tens of ms, helper 10's detection), and a router killed in client mode
   closes its sockets too. A *frozen* (SIGSTOP) car is seen by liveliness only after the lease
   (about 8.6 s instead of 0.9 s); its followers notice it first through the stale policy.
2. **The router's threads run at SCHED_FIFO ``ROUTER_PRIORITY``** (one above the cars' auto
   priority; the cars of a crowded run are time-shared anyway) where the system permits it, so
   the launcher's liveliness token, the cars' status and the rendezvous of a restarted car are
   never queued behind a car's tick. The launcher's own Python thread stays time-shared.
   ``FORMATION_RT_PRIORITY=0`` (or ``off``) keeps the router time-shared too.

A scenario ``[bus] lease_ms`` or ``FORMATION_ZENOH_LEASE_MS`` set by the user wins over (1).
Runs that are not crowded, the virtual clock, and runs on external routers are unchanged.

Not changed, measured: making the cars clients of the router instead of a peer mesh (n (n - 1) / 2
links with gossip). chain20 at 50 Hz, 20 s, idle (issue 9b note): the whole run 157 % of one CPU
as clients against 155 % as peers (the router's process 2.7 % -> 18.5 %: it then relays every
sample), worst car 0.60 against 0.50 % late; and a client run would lose its whole bus with the
launcher, so the cars could no longer tell a dead launcher from a lost router (`bus.liveliness`).
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field

from bus.config import ENV_LEASE, BusSettings
from bus.session import router_settings
from formation.rt_loop import AUTO_CARS_PER_CPU, AUTO_PRIORITY, ENV_PRIORITY

log = logging.getLogger("formation.launcher")

CROWDED_LEASE_MS = 10_000  # transport lease of every process of a crowded run, ms (see 2.)
ROUTER_PRIORITY = AUTO_PRIORITY + 1  # SCHED_FIFO priority of the router's threads (see 3.)


def usable_cpus() -> int:
    """The CPUs this process may run on (affinity, cpusets), at least 1."""
    return len(os.sched_getaffinity(0)) or 1


def is_crowded(n_cars: int, cpus: int | None = None) -> bool:
    """More than ``AUTO_CARS_PER_CPU`` cars per usable CPU."""
    return n_cars > AUTO_CARS_PER_CPU * (cpus or usable_cpus())


@dataclass(frozen=True)
class BusPlan:
    """How the launcher's embedded bus is set up for one run (module docstring).

    Attributes
    ----------
    crowded : the run is crowded (the two changes apply).
    lease_ms : the lease set in every process; None: each process's own settings.
    router_priority : SCHED_FIFO priority asked for the router's threads; None: time-shared.
    why : one line for the launcher's output.
    env : what the children's environment gets (``FORMATION_ZENOH_LEASE_MS``).
    """

    crowded: bool
    lease_ms: int | None = None
    router_priority: int | None = None
    why: str = ""
    env: dict[str, str] = field(default_factory=dict)

    def router_settings(self) -> BusSettings:
        """The embedded router's settings (its lease is the cars' lease)."""
        return router_settings() if self.lease_ms is None else router_settings(
            lease_ms=self.lease_ms)


def bus_plan(n_cars: int, clock: str, lease_named: bool,
             environ: Mapping[str, str] | None = None, cpus: int | None = None) -> BusPlan:
    """The plan of a run of ``n_cars`` cars on the embedded router (module docstring).

    ``clock``: "real" or "virtual"; ``lease_named``: the scenario's ``[bus]`` names lease_ms.
    """
    env = os.environ if environ is None else environ
    cpus = cpus or usable_cpus()
    if clock != "real" or not is_crowded(n_cars, cpus):
        return BusPlan(crowded=False)
    lease = None if lease_named or env.get(ENV_LEASE, "").strip() else CROWDED_LEASE_MS
    fifo = env.get(ENV_PRIORITY, "auto").strip().lower() not in ("0", "off")
    prio = ROUTER_PRIORITY if fifo else None
    why = (f"{n_cars} cars on {cpus} CPUs (more than {AUTO_CARS_PER_CPU} per CPU): lease "
           f"{'as configured' if lease is None else f'{lease / 1000:g} s'}, router "
           f"{f'SCHED_FIFO {prio} where permitted' if prio else 'time-shared'}")
    return BusPlan(crowded=True, lease_ms=lease, router_priority=prio,
                   why=why, env={} if lease is None else {ENV_LEASE: str(lease)})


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
