"""Errors and run metrics from the tables of a run (harness or distributed): ``metrics.json``.

The errors, their interpolation and window statistics are defined in
`formation.analysis.error_series`: leader e_L = |p_L - p*|, follower local e_k = |p_k(t) - p_{k-1}(t
- T_k)| and global g_k = |p_k(t) - p_L(t - D_k)|, from the TRUE positions; time-weighted RMS and max
over a window.

metrics.json fields (``null`` when not available)
-------------------------------------------------
Top level:
    schema_version       1
    eps_s                clutch epsilon of the [eps, end] window (the largest if per car), s
    end_s                last telemetry time over all cars, s
    chain                car ids from the leader down, by (depth, file order)
    cars                 per car id, below
    links                per link "src->dst", below

cars.<id>:  (a car without telemetry rows gets rows = 0 and null everywhere else)
    role                 "leader" or "follower"
    follows              predecessor's car id (null for the leader)
    delay_s              T_k, s (0 for the leader)
    cumulative_delay_s   D_k, the sum of the delays along the chain to the leader, s
    eps_s                this car's clutch epsilon: its [eps, end] window starts here, s
    rows                 telemetry rows
    t_start_s            first telemetry time, s
    t_end_s              last telemetry time, s
    rms_error_m          RMS over [eps, end] of e_L (leader) or the local error e_k, m
    max_error_m          max over [eps, end] of the same, m
    rms_error_last10s_m  RMS over [end - 10, end] (null if the run is shorter than 10 s), m
    max_error_last10s_m  max over the same window, m
    blend_window_s       [15 + D_k, 20 + D_k] (the blend as seen by car k), s
    max_error_blend_m    max over blend_window_s, null unless the run covers all of it, m
    global_rms_error_m   followers: RMS over [eps, end] of g_k (null for the leader), m
    global_max_error_m   followers: max over [eps, end] of g_k, m
    global_rms_error_last10s_m  followers: RMS of g_k over the last 10 s, m
    peak_error_ratio     max_error_m / predecessor's max_error_m when the predecessor is a
                         follower (string stability along the chain), else null
    interp_error_bound_m bound on the interpolation error in the errors above, m
    guards               the car's GuardCounters as a dict (s_min, reversal, saturation,
                         stale_ticks, rest_entries, resumes), null if not given
    guard_ticks          ticks with each telemetry guard flag set: s_min, reversal, saturation
    mode_ticks           ticks in each mode: track, stale, rest, diverged
    diverged             true when the car left its envelope (telemetry mode 3); its error
                         series are cut at that time, so every error above stops growing there
                         (``formation/analysis/chain_metrics.py``)
    diverged_at_s        the detection time (first row in mode 3), s; null if not diverged
    chain_position       k, the car's depth in the chain (leader 0)
    history_outcomes     reference-history insert outcomes (followers), null if not given
    recoveries           followers: one entry per loss of the predecessor, {lost_s, returned_s,
                         detected_s, resumed_s, time_to_1mm_s, max_error_m}; the leader: one
                         per outage of its own computer (restart, pause), same fields
                         (formation/analysis/recoveries.py)
    final_speed_mps      speed of the last telemetry row, m/s
    loop                 the real-time loop's costs, from the car's timing table (null without
                         one: the harness and the virtual clock); its lateness, late and
                         skipped ticks are ``realtime.cars.<id>`` (formation/analysis/realtime.py):
        tick_compute_p50_s      median of timing ``compute_s``, s
        tick_compute_p99_s      99th percentile of the same, s
        sample_to_actuation_p50_s  median of timing ``sample_to_actuation_s``, s
        sample_to_actuation_p99_s  99th percentile of the same, s

links."<src>-><dst>":
    samples              samples the source published between the first and the last one the
                         receiver saw (sequence-number span)
    delivered            of those, delivered (dropped = 0)
    lost                 of those, dropped by the injected impairment or lost in transport
    lost_in_transport    sequence numbers that never reached the receiver (no row in the log)
    loss_ratio           lost / samples
    duplicates           extra copies delivered (rows with duplicate = 1)
    rejected             samples rejected by the receiver's decoder, by reason (dict)
    rejected_total       sum of rejected
    latency_p50_s        median of t_receive_s - t_source_s over delivered copies, s
    latency_p99_s        99th percentile of the same, s
    latency_max_s        max of the same, s
    bus_latency_p50_s    median of t_arrival_s - t_source_s (the bus alone, before the
                         injected impairment; 0 in the harness), s
    bus_latency_p99_s    99th percentile of the same, s
    injected_delay_p50_s median of injected_delay_s over delivered copies, s
    stale_s              time dst's reference was stale (telemetry ``stale`` column integrated
                         over the tick gaps; the last row counts one median gap), s; null if dst
                         does not follow src
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from agents.control_output import MODE_NAMES
from agents.formation_graph import FormationGraph
from formation.analysis.chain_metrics import CHAIN_CAR_FIELDS, car_fields, cut_at_divergence
from formation.analysis.error_series import (
    LAST_WINDOW_S,
    Cars,
    ChainCar,
    ErrorSeries,
    Table,
    chain_from_json,
    chain_info,
    chain_order,
    cumulative_delays,
    error_series,
    interpolation_bound,
    leader_id,
    true_position_at,
    window_stats,
    with_error_columns,
)
from formation.analysis.recoveries import RECOVERY_FIELDS, recovery_metrics

__all__ = [
    "BLEND_WINDOW_S", "LAST_WINDOW_S", "SCHEMA_VERSION", "Cars", "ChainCar", "ErrorSeries", "Table",
    "chain_from_json", "chain_info", "chain_order", "compute_metrics",
    "cumulative_delays", "error_series", "interpolation_bound",
    "leader_id", "stale_time", "true_position_at", "window_stats", "with_error_columns",
]

SCHEMA_VERSION = 1
BLEND_WINDOW_S: tuple[float, float] = (15.0, 20.0)


def _pct(v: np.ndarray, q: float) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if v.size else None


def _max(v: np.ndarray) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.max(v)) if v.size else None


def _loop_metrics(timing: Table | None) -> dict[str, Any] | None:
    """The loop's own costs from its timing table; None without one (harness, virtual clock).
    Lateness, late and skipped ticks are ``realtime.cars.<id>`` (formation/analysis/realtime.py)."""
    if timing is None:
        return None

    def col(name: str) -> np.ndarray:
        if name not in timing:
            raise ValueError(f"timing table lacks column {name!r}")
        return np.asarray(timing[name], dtype=np.float64)

    compute, s2a = col("compute_s"), col("sample_to_actuation_s")
    return {
        "tick_compute_p50_s": _pct(compute, 50),
        "tick_compute_p99_s": _pct(compute, 99),
        "sample_to_actuation_p50_s": _pct(s2a, 50),
        "sample_to_actuation_p99_s": _pct(s2a, 99),
    }


def stale_time(tel: Table) -> float:
    """Integral of the ``stale`` flag over the tick gaps (last row: the median gap), s."""
    t = np.asarray(tel["t_s"], dtype=np.float64)
    if t.size == 0 or "stale" not in tel:
        return 0.0
    stale = np.asarray(tel["stale"], dtype=np.float64) != 0
    gaps = np.diff(t)
    last = float(np.median(gaps)) if gaps.size else 0.0
    return float(np.sum(np.append(gaps, last)[stale]))


def _link_metrics(
    table: Table, dst_tel: Table | None, rejected: Mapping[str, int] | None
) -> dict[str, Any]:
    def col(name: str) -> np.ndarray:
        if name not in table:
            raise ValueError(f"link table lacks column {name!r}")
        return np.asarray(table[name], dtype=np.float64)

    dup = col("duplicate") != 0
    dropped = col("dropped") != 0
    first = ~dup
    seq = col("seq")[first]
    # Samples that never reached the receiver (the bus's DROP congestion control, a restart)
    # leave no row: they are the sequence numbers missing between the first and the last.
    transport_lost = int(seq.max() - seq.min() + 1 - np.unique(seq).size) if seq.size else 0
    samples = int(np.sum(first)) + transport_lost
    lost = int(np.sum(first & dropped)) + transport_lost
    t_src, t_rcv = col("t_source_s"), col("t_receive_s")
    delivered = ~dropped & np.isfinite(t_rcv)
    lat = (t_rcv - t_src)[delivered]
    bus = (col("t_arrival_s") - t_src)[delivered]
    rej = {str(k): int(v) for k, v in (rejected or {}).items()}
    return {
        "samples": samples,
        "delivered": int(np.sum(first & ~dropped)),
        "lost": lost,
        "lost_in_transport": transport_lost,
        "loss_ratio": lost / samples if samples else None,
        "duplicates": int(np.sum(dup)),
        "rejected": rej,
        "rejected_total": int(sum(rej.values())),
        "latency_p50_s": _pct(lat, 50),
        "latency_p99_s": _pct(lat, 99),
        "latency_max_s": _max(lat),
        "bus_latency_p50_s": _pct(bus, 50),
        "bus_latency_p99_s": _pct(bus, 99),
        "injected_delay_p50_s": _pct(col("injected_delay_s")[delivered], 50),
        "stale_s": stale_time(dst_tel) if dst_tel is not None else None,
    }


_CAR_FIELDS: tuple[str, ...] = (
    "role", "follows", "delay_s", "cumulative_delay_s", "eps_s", "rows", "t_start_s", "t_end_s",
    "rms_error_m", "max_error_m", "rms_error_last10s_m", "max_error_last10s_m", "blend_window_s",
    "max_error_blend_m", "global_rms_error_m", "global_max_error_m",
    "global_rms_error_last10s_m", "peak_error_ratio", "interp_error_bound_m", "guards",
    "guard_ticks", "mode_ticks", "history_outcomes", "loop", *CHAIN_CAR_FIELDS,
    *RECOVERY_FIELDS,
)  # fmt: skip


def _null_car(info: ChainCar, d_s: float, eps: float) -> dict[str, Any]:
    out: dict[str, Any] = dict.fromkeys(_CAR_FIELDS)
    out.update(role=info.role, follows=info.follows, delay_s=info.delay_s,
               cumulative_delay_s=d_s, eps_s=eps, rows=0)
    return out


def _eps_per_car(eps_s: float | Mapping[str, float], chain: Mapping[str, ChainCar]
                 ) -> dict[str, float]:
    if isinstance(eps_s, Mapping):
        missing = [c for c in chain if c not in eps_s]
        if missing:
            raise ValueError(f"eps_s has no value for cars {missing}")
        out = {c: float(eps_s[c]) for c in chain}
    else:
        out = {c: float(eps_s) for c in chain}
    for c, v in out.items():
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"eps_s must be finite and >= 0, got {v} for car {c!r}")
    return out


def compute_metrics(
    telemetry: Mapping[str, Table],
    links: Mapping[tuple[str, str], Table] | None,
    cars: Cars,
    eps_s: float | Mapping[str, float],
    timing: Mapping[str, Table] | None = None,
    guards: Mapping[str, Mapping[str, int]] | None = None,
    rejected: Mapping[tuple[str, str], Mapping[str, int]] | None = None,
    history_outcomes: Mapping[str, Mapping[str, int]] | None = None,
    blend_window_s: tuple[float, float] | None = BLEND_WINDOW_S,
    series: Mapping[str, ErrorSeries] | None = None,
) -> dict[str, Any]:
    """The metrics of a run (the content of ``metrics.json``; fields in the module docstring).

    Parameters
    ----------
    telemetry : dict car_id -> telemetry table (``cars/<id>.parquet`` columns).
    links : dict (src, dst) -> per-link sample log, or None.
    cars : chain information, see :func:`chain_info` (e.g. ``SimConfig.cars``).
    eps_s : clutch epsilon, s: start of the [eps, end] window; one value or one per car id.
    timing : dict car_id -> loop-timing table (distributed runs), or None.
    guards : dict car_id -> GuardCounters as a dict, or None.
    rejected : dict (src, dst) -> {reason: count} of decoder rejections, or None.
    history_outcomes : dict car_id -> {outcome: count}, or None.
    blend_window_s : (start, end) of the reference blend, s, shifted by D_k per car; None to skip.
    series : the cars' `error_series`, when the caller has computed them already (to write the
        error columns as well); computed here otherwise.

    Returns
    -------
    dict
        JSON-ready (NaN only where a value is undefined; ``write_json`` writes it as null).
    """
    chain = chain_info(cars)
    eps_of = _eps_per_car(eps_s, chain)
    if series is None:
        series = error_series(telemetry, chain)
    series = cut_at_divergence(series, telemetry)  # idempotent
    dsum = cumulative_delays(chain)
    depth = FormationGraph.of(chain.values()).depth
    end_all = max((float(series[c].t_s[-1]) for c in series), default=0.0)
    cars_out: dict[str, Any] = {}
    for cid in chain_order(chain):
        info = chain[cid]
        if cid not in series:  # no telemetry at all: the car's fields stay null
            cars_out[cid] = {**_null_car(info, dsum[cid], eps_of[cid]),
                             **car_fields(None, depth[cid])}
            continue
        s, tel = series[cid], telemetry[cid]
        t = s.t_s
        t0, t1 = float(t[0]), float(t[-1])
        half_tick = 0.5 * float(np.median(np.diff(t))) if t.size > 1 else 0.0
        eps = eps_of[cid]
        rms, mx = window_stats(t, s.error_m, eps, t1)
        has_last = t1 - LAST_WINDOW_S >= t0 - half_tick
        rms10, mx10 = window_stats(t, s.error_m, t1 - LAST_WINDOW_S, t1) if has_last else (
            None, None)
        blend = None
        mx_blend = None
        if blend_window_s is not None:
            blend = [blend_window_s[0] + dsum[cid], blend_window_s[1] + dsum[cid]]
            if t0 <= blend[0] + half_tick and t1 >= blend[1] - half_tick:
                mx_blend = window_stats(t, s.error_m, blend[0], blend[1])[1]
        g_rms = g_max = g_rms10 = None
        if s.global_error_m is not None:
            g_rms, g_max = window_stats(t, s.global_error_m, eps, t1)
            if has_last:
                g_rms10 = window_stats(t, s.global_error_m, t1 - LAST_WINDOW_S, t1)[0]
        flags = {
            k: int(np.sum(np.asarray(tel[f"guard_{k}"]) != 0)) if f"guard_{k}" in tel else None
            for k in ("s_min", "reversal", "saturation")
        }
        mode = np.asarray(tel["mode"]) if "mode" in tel else None
        modes = {
            name: int(np.sum(mode == code)) if mode is not None else None
            for code, name in MODE_NAMES.items()
        }
        cars_out[cid] = {
            "role": info.role,
            "follows": info.follows,
            "delay_s": info.delay_s,
            "cumulative_delay_s": dsum[cid],
            "eps_s": eps,
            "rows": int(t.size),
            "t_start_s": t0,
            "t_end_s": t1,
            "rms_error_m": rms,
            "max_error_m": mx,
            "rms_error_last10s_m": rms10,
            "max_error_last10s_m": mx10,
            "blend_window_s": blend,
            "max_error_blend_m": mx_blend,
            "global_rms_error_m": g_rms,
            "global_max_error_m": g_max,
            "global_rms_error_last10s_m": g_rms10,
            "peak_error_ratio": None,
            "interp_error_bound_m": s.interp_error_bound_m,
            "guards": dict(guards[cid]) if guards is not None and cid in guards else None,
            "guard_ticks": flags,
            "mode_ticks": modes,
            "history_outcomes": (
                dict(history_outcomes[cid])
                if history_outcomes is not None and cid in history_outcomes
                else None
            ),
            "loop": _loop_metrics((timing or {}).get(cid)),
            **car_fields(tel, depth[cid]),
        }
        link = (links or {}).get((str(info.follows), cid)) if info.follows else None
        cars_out[cid].update(  # recoveries, final_speed_mps (formation/analysis/recoveries.py)
            recovery_metrics(tel, s.error_m, link, info.role == "follower"))
    for cid, info in chain.items():
        if info.role == "follower" and chain[str(info.follows)].role == "follower":
            mine, theirs = cars_out[cid]["max_error_m"], cars_out[str(info.follows)]["max_error_m"]
            if mine is not None and theirs:
                cars_out[cid]["peak_error_ratio"] = mine / theirs
    links_out: dict[str, Any] = {}
    for (src, dst), table in sorted((links or {}).items()):
        follows = dst in chain and chain[dst].follows == src and dst in series
        links_out[f"{src}->{dst}"] = _link_metrics(
            table,
            telemetry[dst] if follows else None,
            (rejected or {}).get((src, dst)),
        )
    metrics = {
        "schema_version": SCHEMA_VERSION,
        "eps_s": max(eps_of.values()),
        "end_s": end_all,
        "chain": chain_order(chain),
        "cars": cars_out,
        "links": links_out,
    }
    return metrics
