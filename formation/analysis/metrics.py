"""Errors and run metrics from the tables of a run (harness or distributed): ``metrics.json``.

The errors, their interpolation and window statistics are defined in
`formation.analysis.error_series`: leader e_L = |p_L - p*|, follower local e_k = |p_k(t) - p_{k-1}(t
- T_k)| and global g_k = |p_k(t) - p_L(t - D_k)|, from the TRUE positions; time-weighted RMS and max
over a window.

Every field of ``metrics.json``, with its unit, is in its model,
`formation.analysis.metrics_model` (JSON Schema: ``docs/metrics.schema.json``). This module
computes the part that comes from the tables (`compute_metrics` -> `TableMetrics`); the run's own
account and the verdicts are added by the recorder (``formation/process/recorder.py``) and the
one-process run (``formation/launch/inprocess.py``) with `Metrics.assemble`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from agents.config import ReferenceConfig
from agents.control_output import MODE_DIVERGED, MODE_REST, MODE_STALE, MODE_TRACK
from agents.formation_graph import FormationGraph
from agents.references import PaperBlend, make_reference
from formation.analysis.chain_metrics import car_fields, cut_at_divergence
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
from formation.analysis.metrics_model import (
    CarMetrics,
    GuardCounts,
    GuardTicks,
    HistoryOutcomes,
    LinkMetrics,
    LoopCosts,
    ModeTicks,
    ObserverErrors,
    ObserverMetrics,
    RunKind,
    TableMetrics,
)
from formation.analysis.recoveries import recovery_metrics

__all__ = [
    "LAST_WINDOW_S", "Cars", "ChainCar", "ErrorSeries", "Table", "blend_window",
    "chain_from_json", "chain_info", "chain_order", "compute_metrics",
    "cumulative_delays", "error_series", "interpolation_bound",
    "leader_id", "observer_errors", "stale_time", "true_position_at", "window_stats",
    "with_error_columns",
]

def blend_window(reference: ReferenceConfig) -> tuple[float, float] | None:
    """[blend_start_s, blend_end_s] of a ``paper_blend`` reference, s; None for other kinds."""
    ref = make_reference(reference)
    return (float(ref.t0), float(ref.t1)) if isinstance(ref, PaperBlend) else None


def _pct(v: np.ndarray, q: float) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if v.size else None


def _max(v: np.ndarray) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.max(v)) if v.size else None


def _column(table: Table, name: str, what: str) -> np.ndarray:
    if name not in table:
        raise ValueError(f"{what} table lacks column {name!r}")
    return np.asarray(table[name], dtype=np.float64)


def _loop_metrics(timing: Table | None) -> LoopCosts | None:
    """The loop's own costs from its timing table; None without one (harness, virtual clock).
    Lateness, late and skipped ticks are in the real-time verdict (analysis/realtime.py)."""
    if timing is None:
        return None
    compute = _column(timing, "compute_s", "timing")
    s2a = _column(timing, "sample_to_actuation_s", "timing")
    return LoopCosts(
        tick_compute_p50_s=_pct(compute, 50),
        tick_compute_p99_s=_pct(compute, 99),
        sample_to_actuation_p50_s=_pct(s2a, 50),
        sample_to_actuation_p99_s=_pct(s2a, 99),
    )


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
    table: Table, dst_tel: Table | None, rejected: Mapping[str, int] | None,
    kind: RunKind = "real",
) -> LinkMetrics:
    """One link's figures. Only on the real clock does the log come from the bus's receive side
    (bus latency, samples lost in transport); the virtual clock replays the harness's links
    (t_arrival_s = t_source_s, a sequence gap is an error) and the harness has no decoder
    either: null where the kind of run has no such figure."""

    def col(name: str) -> np.ndarray:
        return _column(table, name, "link")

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
    over_bus = kind == "real"
    decoded = kind != "inprocess"
    rej = {str(k): int(v) for k, v in (rejected or {}).items()}
    return LinkMetrics(
        samples=samples,
        delivered=int(np.sum(first & ~dropped)),
        lost=lost,
        lost_in_transport=transport_lost if over_bus else None,
        loss_ratio=lost / samples if samples else None,
        duplicates=int(np.sum(dup)),
        rejected=rej if decoded else None,
        rejected_total=int(sum(rej.values())) if decoded else None,
        latency_p50_s=_pct(lat, 50),
        latency_p99_s=_pct(lat, 99),
        latency_max_s=_max(lat),
        bus_latency_p50_s=_pct(bus, 50) if over_bus else None,
        bus_latency_p99_s=_pct(bus, 99) if over_bus else None,
        injected_delay_p50_s=_pct(col("injected_delay_s")[delivered], 50),
        stale_s=stale_time(dst_tel) if dst_tel is not None else None,
    )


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


def _guards(counts: Mapping[str, int] | None, follower: bool) -> GuardCounts | None:
    """The car's own counters; the stale/rest ones exist for a follower only."""
    if counts is None:
        return None
    own = {k: int(counts[k]) for k in ("s_min", "reversal", "saturation")}
    mine = {k: int(counts[k]) if follower else None
            for k in ("stale_ticks", "rest_entries", "resumes")}
    return GuardCounts(**own, **mine)


def _guard_ticks(tel: Table) -> GuardTicks:
    return GuardTicks(**{k: int(np.sum(_column(tel, f"guard_{k}", "telemetry") != 0))
                         for k in ("s_min", "reversal", "saturation")})


def _mode_ticks(tel: Table, follower: bool) -> ModeTicks:
    mode = _column(tel, "mode", "telemetry")

    def rows(code: int) -> int:
        return int(np.sum(mode == code))

    return ModeTicks(track=rows(MODE_TRACK), stale=rows(MODE_STALE) if follower else None,
                     rest=rows(MODE_REST) if follower else None, diverged=rows(MODE_DIVERGED))


#: (estimate columns, truth columns) of each observer row (agents/laws/gpi_truth.py).
OBSERVER_ROWS: dict[str, tuple[tuple[str, str], tuple[str, str]]] = {
    "e1_m": (("e1x_hat", "e1y_hat"), ("e1x_true", "e1y_true")),
    "e2_mps": (("e2x_hat", "e2y_hat"), ("e2x_true", "e2y_true")),
    "z1_mps2": (("z1x", "z1y"), ("z1x_true", "z1y_true")),
}


def observer_errors(tel: Table) -> dict[str, np.ndarray] | None:
    """|estimate - truth| per row of the observer (`OBSERVER_ROWS`), or None without the truth
    columns (a law without a GPI observer, a run on the real clock)."""
    if any(c not in tel for _, truth in OBSERVER_ROWS.values() for c in truth):
        return None
    def col(name: str) -> np.ndarray:
        return _column(tel, name, "telemetry")

    return {name: np.hypot(col(est[0]) - col(truth[0]), col(est[1]) - col(truth[1]))
            for name, (est, truth) in OBSERVER_ROWS.items()}


def _observer_metrics(tel: Table, eps_s: float, t_end_s: float) -> ObserverMetrics | None:
    errors = observer_errors(tel)
    if errors is None:
        return None
    t = _column(tel, "t_s", "telemetry")
    rms = {name: window_stats(t, e, eps_s, t_end_s)[0] for name, e in errors.items()}
    return ObserverMetrics(rms_error=ObserverErrors(**rms))


def compute_metrics(
    telemetry: Mapping[str, Table],
    links: Mapping[tuple[str, str], Table] | None,
    cars: Cars,
    eps_s: float | Mapping[str, float],
    timing: Mapping[str, Table] | None = None,
    guards: Mapping[str, Mapping[str, int]] | None = None,
    rejected: Mapping[tuple[str, str], Mapping[str, int]] | None = None,
    history_outcomes: Mapping[str, Mapping[str, int]] | None = None,
    blend_window_s: tuple[float, float] | None = None,
    series: Mapping[str, ErrorSeries] | None = None,
    kind: RunKind = "real",
) -> TableMetrics:
    """The figures of a run's tables (`formation.analysis.metrics_model.TableMetrics`).

    Parameters
    ----------
    telemetry : dict car_id -> telemetry table (``cars/<id>.parquet`` columns).
    links : dict (src, dst) -> per-link sample log, or None.
    cars : chain information, see :func:`chain_info` (e.g. ``SimConfig.cars``).
    eps_s : clutch epsilon, s: start of the [eps, end] window; one value or one per car id.
    timing : dict car_id -> loop-timing table (distributed runs), or None.
    guards : dict car_id -> GuardCounters as a dict, or None.
    rejected : dict (src, dst) -> {reason: count} of decoder rejections, or None.
    history_outcomes : dict car_id -> {outcome: count} (followers), or None.
    blend_window_s : (start, end) of the reference's blend, s (:func:`blend_window`), shifted by
        D_k per car; None: the reference has none.
    series : the cars' `error_series`, when the caller has computed them already (to write the
        error columns as well); computed here otherwise.
    kind : how the run ran (`RunKind`): "real" (the link logs are the bus's receive side),
        "virtual" (they replay the harness's: no bus latency, no transport loss) or
        "inprocess" (the harness: no decoder either, so no rejections).

    Raises
    ------
    ValueError
        A bad chain or eps_s, a table without a column the figures need.
    """
    chain = chain_info(cars)
    eps_of = _eps_per_car(eps_s, chain)
    if series is None:
        series = error_series(telemetry, chain)
    series = cut_at_divergence(series, telemetry)  # idempotent
    dsum = cumulative_delays(chain)
    depth = FormationGraph.of(chain.values()).depth
    end_all = max((float(series[c].t_s[-1]) for c in series), default=0.0)
    cars_out: dict[str, CarMetrics] = {}
    for cid in chain_order(chain):
        info = chain[cid]
        follower = info.role == "follower"
        blend = (None if blend_window_s is None else
                 (blend_window_s[0] + dsum[cid], blend_window_s[1] + dsum[cid]))
        common = dict(
            role=info.role, follows=info.follows, delay_s=info.delay_s,
            cumulative_delay_s=dsum[cid], eps_s=eps_of[cid], blend_window_s=blend,
            guards=_guards((guards or {}).get(cid), follower),
            history_outcomes=(HistoryOutcomes(**history_outcomes[cid])
                              if follower and history_outcomes and cid in history_outcomes
                              else None),
        )
        if cid not in series:  # no telemetry at all: the car's figures stay null
            cars_out[cid] = CarMetrics(
                **common, rows=0, t_end_s=None, rms_error_m=None, max_error_m=None,
                rms_error_last10s_m=None, max_error_last10s_m=None, max_error_blend_m=None,
                global_rms_error_m=None, global_max_error_m=None,
                global_rms_error_last10s_m=None, peak_error_ratio=None,
                interp_error_bound_m=None, guard_ticks=None, mode_ticks=None,
                loop=_loop_metrics((timing or {}).get(cid)), recoveries=None,
                final_speed_mps=None, **car_fields(None, depth[cid]))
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
        mx_blend = None
        if blend is not None and t0 <= blend[0] + half_tick and t1 >= blend[1] - half_tick:
            mx_blend = window_stats(t, s.error_m, blend[0], blend[1])[1]
        g_rms = g_max = g_rms10 = None
        if s.global_error_m is not None:
            g_rms, g_max = window_stats(t, s.global_error_m, eps, t1)
            if has_last:
                g_rms10 = window_stats(t, s.global_error_m, t1 - LAST_WINDOW_S, t1)[0]
        link = (links or {}).get((str(info.follows), cid)) if follower else None
        recoveries, final_speed = recovery_metrics(tel, s.error_m, link, follower)
        cars_out[cid] = CarMetrics(
            **common,
            rows=int(t.size),
            t_end_s=t1,
            rms_error_m=rms,
            max_error_m=mx,
            rms_error_last10s_m=rms10,
            max_error_last10s_m=mx10,
            max_error_blend_m=mx_blend,
            global_rms_error_m=g_rms,
            global_max_error_m=g_max,
            global_rms_error_last10s_m=g_rms10,
            peak_error_ratio=None,
            # the leader's error needs no interpolation: a bound exists for followers only
            interp_error_bound_m=s.interp_error_bound_m if follower else None,
            guard_ticks=_guard_ticks(tel),
            mode_ticks=_mode_ticks(tel, follower),
            loop=_loop_metrics((timing or {}).get(cid)),
            recoveries=recoveries,
            final_speed_mps=final_speed,
            observer=_observer_metrics(tel, eps, t1),
            **car_fields(tel, depth[cid]),
        )
    for cid, info in chain.items():
        if info.role == "follower" and chain[str(info.follows)].role == "follower":
            mine, theirs = cars_out[cid].max_error_m, cars_out[str(info.follows)].max_error_m
            if mine is not None and theirs:
                cars_out[cid] = cars_out[cid].model_copy(
                    update={"peak_error_ratio": mine / theirs})
    links_out: dict[str, LinkMetrics] = {}
    for (src, dst), table in sorted((links or {}).items()):
        follows = dst in chain and chain[dst].follows == src and dst in series
        links_out[f"{src}->{dst}"] = _link_metrics(
            table,
            telemetry[dst] if follows else None,
            (rejected or {}).get((src, dst)),
            kind,
        )
    return TableMetrics(end_s=end_all, chain=chain_order(chain), cars=cars_out,
                        links=links_out)
