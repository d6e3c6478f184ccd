"""Loss and recovery events of each car, and every car's final speed (``metrics.json``).

Ground truth of a loss comes from the receive side: the follower's link table (one row per
sample of its predecessor that reached its subscription, with ``t_source_s`` and ``dropped``).
A *loss event* is a gap longer than ``LOSS_GAP_S`` between consecutive delivered samples
(dropped = 0), or from the last delivered sample to the end of the follower's telemetry: every
fault ends up there, whatever caused it (a link outage, a partition, a killed, paused or
restarted predecessor, a lost router). Per event (times in s, run clock):

- ``lost_s``: source time of the last sample delivered before the gap;
- ``returned_s``: source time of the first sample delivered after it (null: never came back);
- ``detected_s``: the follower's first tick at or after ``lost_s`` not in mode track (it went
  stale, or a liveliness loss made it stop); null if it never noticed;
- ``resumed_s``: its first tick in mode track after ``detected_s`` (null: still stopped);
- ``time_to_1mm_s``: from ``returned_s`` until the local error |p_k(t) - p_{k-1}(t - T)| stays
  below 1 mm to the end of the event's window (the next event's ``lost_s`` or the end of the
  run); 0 if it never reached 1 mm after the return; null if it never came back below 1 mm or
  the predecessor never returned;
- ``max_error_m``: the largest local error from ``lost_s`` to the end of the event's window.

The leader has no predecessor; its loss events are the outages of its own computer: a gap
longer than ``LOSS_GAP_S`` in its own telemetry (killed and restarted, or paused). Per event:

- ``lost_s``: its last tick before the gap (the old computer's last row);
- ``returned_s``, ``detected_s``, ``resumed_s``: its first tick after the gap. The new (or
  thawed) computer knows at once that it starts again, and it tracks from that tick: its
  reference p*(t) shifted by the restart's catch-up (``agents/leader.py`` ``start_at_rest``);
- ``time_to_1mm_s``: from ``returned_s`` until |p_L(t) - p*(t)| stays below 1 mm, as above
  (p* unshifted: the telemetry's reference columns);
- ``max_error_m``: the largest |p_L - p*| from ``lost_s`` to the end of the event's window.

A leader killed for good has no entry (its telemetry just ends there). A follower's own
computer outages are entries too, unless a loss of its predecessor's samples covers them
already (distributed, a frozen follower receives nothing; in one process its samples wait).

``final_speed_mps``: the speed of the car's last telemetry row (every car), m/s.
``loss_intervals(car, t_end_s)`` gives the [lost_s, end] intervals the time plot shades.

Verdict (``recovery_verdict``, ``metrics.json`` ``recovery``): a car *did not recover* when

- it diverged (``formation/analysis/chain_metrics.py``) after the run's first loss event, or
- its telemetry ends more than ``STOP_TOL_S`` before the run's end and no declared kill explains
  it (it stopped itself or crashed), or
- after a loss whose predecessor came back, it never got back below 1 mm before the next loss or
  the end of the run (``time_to_1mm_s`` null), or
- its predecessor never came back, or a car ahead of it in the chain was killed for good
  (:func:`stranded_cars`: its predecessor then rests, and a car at rest is no trajectory a
  non-holonomic car converges onto within 1 mm), and it is not at rest at the end (final speed
  over ``REST_SPEED_MPS``).

A run whose verdict is not ok says so (the launcher's warning) and ends with
``ExitCode.NOT_RECOVERED``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import numpy as np

from formation.analysis.metrics_model import CarMetrics, Recovery, RecoveryVerdict
from formation.exit_codes import ExitCode

LOSS_GAP_S = 0.5  # delivered samples further apart than this: a loss event, s (start-up
# stalls of a loaded machine reach 0.2-0.4 s; a follower with T = 0.5 s rides those out)
ERROR_BOUND_M = 1e-3  # the "1 mm" of time_to_1mm_s, m
STOP_TOL_S = 0.5  # telemetry ending this long before the run's end: the car stopped early, s
REST_SPEED_MPS = 0.05  # a car this slow at the end is at rest, m/s

Table = Mapping[str, np.ndarray]


def _first(t: np.ndarray, mask: np.ndarray) -> float | None:
    idx = np.nonzero(mask)[0]
    return float(t[idx[0]]) if idx.size else None


def recovery_events(tel: Table, error_m: np.ndarray, link: Table | None) -> list[Recovery]:
    """The loss events of one follower (module docstring).

    Parameters
    ----------
    tel : the follower's telemetry (``t_s``, ``mode``).
    error_m : its local error series on ``tel["t_s"]``, m (NaN where unknown).
    link : its predecessor's link table (``t_source_s``, ``dropped``), or None.
    """
    t = np.asarray(tel["t_s"], dtype=np.float64)
    if link is None or t.size == 0 or "mode" not in tel:
        return []
    mode = np.asarray(tel["mode"])
    src = np.asarray(link["t_source_s"], dtype=np.float64)
    ok = (np.asarray(link["dropped"]) == 0) & np.isfinite(src)
    src = np.unique(src[ok])
    if src.size == 0:
        return []
    t_end = float(t[-1])
    gaps: list[tuple[float, float | None]] = []
    d = np.diff(src)
    for i in np.nonzero(d > LOSS_GAP_S)[0]:
        gaps.append((float(src[i]), float(src[i + 1])))
    if t_end - float(src[-1]) > LOSS_GAP_S + 1.0:  # never came back (allow the delay T < 1 s)
        gaps.append((float(src[-1]), None))
    e = np.asarray(error_m, dtype=np.float64)
    out: list[Recovery] = []
    for k, (lost, back) in enumerate(gaps):
        win_end = gaps[k + 1][0] if k + 1 < len(gaps) else t_end
        detected = _first(t, (t >= lost) & (t <= win_end) & (mode != 0))
        resumed = None
        if detected is not None:
            resumed = _first(t, (t > detected) & (t <= win_end) & (mode == 0))
        in_win = (t >= lost) & (t <= win_end) & np.isfinite(e)
        max_err = float(np.max(e[in_win])) if np.any(in_win) else None
        t_1mm = None if back is None else _time_to_bound(t, e, back, win_end)
        out.append(Recovery(lost_s=lost, returned_s=back, detected_s=detected,
                            resumed_s=resumed, time_to_1mm_s=t_1mm, max_error_m=max_err))
    return out


def _time_to_bound(t: np.ndarray, e: np.ndarray, back: float, win_end: float) -> float | None:
    """From `back` until e stays below ERROR_BOUND_M to win_end, s (module docstring)."""
    win = np.nonzero((t >= back) & (t <= win_end))[0]
    if win.size == 0 or not np.isfinite(e[win[-1]]):  # no error known at the end (diverged)
        return None
    after = (t >= back) & (t <= win_end) & np.isfinite(e)
    above = np.nonzero(after & (e >= ERROR_BOUND_M))[0]
    if above.size == 0:
        return 0.0
    if above[-1] + 1 < t.size and t[above[-1] + 1] <= win_end:
        return float(t[above[-1] + 1] - back)
    return None


def leader_outages(tel: Table, error_m: np.ndarray) -> list[Recovery]:
    """The outages of the leader's own computer (module docstring), from its telemetry
    (``t_s``) and its error series |p_L - p*| on it, m."""
    t = np.asarray(tel["t_s"], dtype=np.float64)
    e = np.asarray(error_m, dtype=np.float64)
    if t.size < 2:
        return []
    gaps = np.nonzero(np.diff(t) > LOSS_GAP_S)[0]
    out: list[Recovery] = []
    for k, i in enumerate(gaps):
        lost, back = float(t[i]), float(t[i + 1])
        win_end = float(t[gaps[k + 1]]) if k + 1 < gaps.size else float(t[-1])
        in_win = (t >= lost) & (t <= win_end) & np.isfinite(e)
        out.append(Recovery(lost_s=lost, returned_s=back, detected_s=back, resumed_s=back,
                            time_to_1mm_s=_time_to_bound(t, e, back, win_end),
                            max_error_m=float(np.max(e[in_win])) if np.any(in_win) else None))
    return out


def recovery_metrics(tel: Table, error_m: np.ndarray | None, link: Table | None,
                     follower: bool) -> tuple[list[Recovery] | None, float | None]:
    """(recoveries, final speed in m/s) of one car: a follower's losses of its predecessor and
    either role's outages of its computer; recoveries None without an error series, the speed
    None without rows."""
    v = np.asarray(tel["v_mps"], dtype=np.float64) if "v_mps" in tel else np.zeros(0)
    final = float(v[-1]) if v.size else None
    if error_m is None:
        return None, final
    own = leader_outages(tel, error_m)  # outages of the car's own computer
    if not follower:
        return own, final
    events = recovery_events(tel, error_m, link)
    for o in own:  # a frozen follower: in one process its samples wait, so no link gap shows
        end = o.returned_s
        if not any(e.lost_s <= (end if end is not None else math.inf)
                   and (e.returned_s or math.inf) >= o.lost_s for e in events):
            events.append(o)
    events.sort(key=lambda e: e.lost_s)
    return events, final


def loss_intervals(car: CarMetrics, t_end_s: float) -> list[tuple[float, float]]:
    """[lost_s, resumed_s (or returned_s, or the end)] of every recovery of one car, s."""
    out = []
    for r in car.recoveries or []:
        end = r.resumed_s or r.returned_s or t_end_s
        out.append((float(r.lost_s), float(end)))
    return out


def recovery_verdict(cars: Mapping[str, CarMetrics], duration_s: float,
                     killed: set[str] | frozenset[str] = frozenset()) -> RecoveryVerdict:
    """Which cars did not recover, and why (module docstring).

    Parameters
    ----------
    cars : the metrics of every car (``t_end_s``, ``recoveries``, ``final_speed_mps``,
        ``diverged_at_s``).
    duration_s : the run's duration, s.
    killed : cars with a declared kill fault (their telemetry ends by design).
    """
    out: dict[str, str] = {}
    losses = [r.lost_s for c in cars.values() for r in c.recoveries or []]
    first_loss = min(losses, default=math.inf)
    stranded = stranded_cars(cars, killed)
    for cid, c in cars.items():
        if cid in killed:
            continue
        t_end = c.t_end_s
        if t_end is None:
            out[cid] = "no telemetry at all"
            continue
        if c.diverged_at_s is not None and c.diverged_at_s >= first_loss:
            out[cid] = f"diverged at t = {c.diverged_at_s:.3f} s, after a loss"
            continue
        if duration_s - t_end > STOP_TOL_S:
            out[cid] = (f"stopped at t = {t_end:.3f} s, before the end of the run "
                        f"({duration_s:g} s)")
            continue
        for r in c.recoveries or []:
            if r.returned_s is None or cid in stranded:
                v = c.final_speed_mps
                if v is not None and abs(v) > REST_SPEED_MPS:
                    gone = ("a car ahead of it was killed for good" if cid in stranded
                            else f"its predecessor never came back after t = {r.lost_s:.2f} s")
                    out[cid] = f"{gone} and it is not at rest ({v:.3f} m/s at the end)"
            elif r.time_to_1mm_s is None:
                out[cid] = (f"not back within {1e3 * ERROR_BOUND_M:g} mm after the loss at "
                            f"t = {r.lost_s:.2f} s (its reference returned at "
                            f"{r.returned_s:.2f} s)")
            if cid in out:
                break
    return RecoveryVerdict(ok=not out, not_recovered=out)


def stranded_cars(cars: Mapping[str, CarMetrics], killed: set[str] | frozenset[str]
              ) -> frozenset[str]:
    """Cars with a car killed for good ahead of them in the chain (not the predecessor itself
    necessarily): their predecessor rests, so they rest too and cannot track it within 1 mm
    (a car at rest is no trajectory a non-holonomic car converges onto)."""
    out = set()
    for cid in cars:
        seen, up = {cid}, cars[cid].follows
        while up is not None and up not in seen:
            if up in killed:
                out.add(cid)
                break
            seen.add(up)
            up = cars[up].follows if up in cars else None
    return frozenset(out)


def check_recovery(verdict: RecoveryVerdict | None, warn: Callable[[str], None]) -> int:
    """Warn, naming each car and why, when a car did not recover from a fault (``metrics.json``'s
    ``recovery``; None without metrics: nothing to judge); the exit code
    (``ExitCode.NOT_RECOVERED`` then, else 0)."""
    if verdict is None or verdict.ok:
        return ExitCode.OK
    bad = verdict.not_recovered
    warn("WARNING: cars did not recover: " + "; ".join(f"{c}: {why}" for c, why in bad.items()))
    return ExitCode.NOT_RECOVERED
