"""Real-time verdict of a distributed run: did every car hold real time? (never silent)

A car process ticks on the nominal grid t_k = k / f and catches up when late
(``formation/process/car.py``); its timing table has, per tick, ``lateness_s`` = the time the
tick actually ran minus t_k. A tick is *late* when it ran a whole control period or more after its
deadline (its input reached the emulated plant after the next tick's deadline); a tick the loop
skipped after its computer was frozen (``skipped``, formation/process/rt_loop.py) counts as a late
tick too. A car held real
time when

- at most ``LATE_FRACTION_MAX`` of its ticks were late, and
- its largest lag (max ``lateness_s``) stayed at or below ``LAG_BOUND_S``.

``realtime_metrics(timing, rates)`` gives ``metrics.json``'s ``realtime``
(`formation.analysis.metrics_model.RealtimeVerdict`: ``ok``, ``host_steal_fraction_max``, one
`CarRealtime` per car; the steal: formation/process/host_steal.py); ``check_realtime`` prints
the launcher's warning (naming the cars, with the words "real time") and turns the run's exit
code into ``ExitCode.NOT_REALTIME`` under ``--strict-realtime``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from formation.analysis.metrics_model import CarRealtime, RealtimeVerdict
from formation.exit_codes import ExitCode

LATE_FRACTION_MAX = 0.01  # of the ticks, per car
LAG_BOUND_S = 0.05  # largest tolerated lag behind the nominal grid, s


def car_realtime(timing: Mapping[str, np.ndarray], rate_hz: float) -> CarRealtime:
    """Per-car figures from one timing table (``formation.rundir.directory.TIMING_COLUMNS``)."""
    lateness = np.asarray(timing.get("lateness_s", np.zeros(0)), dtype=np.float64)
    t = np.asarray(timing.get("t_s", np.zeros(0)), dtype=np.float64)
    jumped = np.asarray(timing.get("skipped", np.zeros(0)), dtype=np.float64)
    skipped = int(np.nansum(jumped)) if jumped.size else 0  # ticks a frozen loop never ran
    n = int(lateness.size) + skipped
    dt = 1.0 / float(rate_hz)
    late = int(np.count_nonzero(lateness >= dt)) + skipped if n else 0
    actual = t + lateness  # when each tick actually ran (run clock), s
    period_max = float(np.max(np.diff(actual))) if n > 1 else None
    frac = late / n if n else None
    lag_max = float(np.max(lateness)) if lateness.size else None
    ok = frac is not None and lag_max is not None and frac <= LATE_FRACTION_MAX and (
        lag_max <= LAG_BOUND_S
    )
    return CarRealtime(
        ok=bool(ok), ticks=n, late_ticks=late, late_fraction=frac, skipped_ticks=skipped,
        lag_max_s=lag_max,
        lag_p99_s=float(np.percentile(lateness, 99)) if lateness.size else None,
        tick_period_max_s=period_max,
    )


_NO_TIMING = CarRealtime(ok=False, ticks=0, late_ticks=0, late_fraction=None, skipped_ticks=0,
                         lag_max_s=None, lag_p99_s=None, tick_period_max_s=None)


def realtime_metrics(
    timing: Mapping[str, Mapping[str, np.ndarray]], rates_hz: Mapping[str, float],
    runtime: Mapping[str, Mapping[str, Any]] | None = None,
) -> RealtimeVerdict:
    """``metrics.json``'s ``realtime`` from every car's timing table (a car without one fails).

    ``runtime``: per car, its final report's ``runtime``; its ``host_steal_fraction`` gives
    ``host_steal_fraction_max`` (the runtime itself is in the run's final reports).
    """
    cars = {cid: car_realtime(timing[cid], rate) if cid in timing else _NO_TIMING
            for cid, rate in rates_hz.items()}
    steals = [float(info["host_steal_fraction"]) for cid, info in (runtime or {}).items()
              if cid in cars and info and info.get("host_steal_fraction") is not None]
    return RealtimeVerdict(
        ok=all(c.ok for c in cars.values()),
        # the largest share of its machine that the hypervisor took during a car's loop
        # (formation/process/host_steal.py); None where no car could measure it
        host_steal_fraction_max=max(steals) if steals else None,
        cars=cars,
    )


def check_realtime(rt: RealtimeVerdict | None, strict: bool, warn: Callable[[str], None]
                   ) -> int:
    """Warn when a car did not hold real time (``metrics.json``'s ``realtime``, None when it
    has none); the exit code (0, or 3 when ``strict``)."""
    if rt is None:
        warn("WARNING: no real time verdict (metrics.json has no 'realtime'); "
             "the loop timing could not be checked")
        return ExitCode.NOT_REALTIME if strict else 0
    if rt.ok:
        return 0
    details = []
    for c, v in rt.cars.items():
        if v.ok:
            continue
        frac, lag, skipped = v.late_fraction, v.lag_max_s, v.skipped_ticks
        details.append(
            f"{c} ({'-' if frac is None else f'{100 * frac:.2f} %'} late ticks"
            f"{f', {skipped} of them skipped while frozen' if skipped else ''}, max lag "
            f"{'-' if lag is None else f'{1e3 * lag:.1f} ms'})"
        )
    steal = rt.host_steal_fraction_max
    host = ("" if steal is None else
            f"; meanwhile the hypervisor took {100 * steal:.2f} % of the machine's CPU time "
            "(steal)")
    warn(f"WARNING: cars did not hold real time: {', '.join(details)}; bound "
         f"{100 * LATE_FRACTION_MAX:g} % late ticks and {1e3 * LAG_BOUND_S:g} ms lag; their "
         f"figures include the machine's scheduling noise{host} (try --clock virtual)")
    return ExitCode.NOT_REALTIME if strict else 0
