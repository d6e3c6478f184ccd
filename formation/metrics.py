"""Errors and run metrics from the tables of a run (harness or distributed): ``metrics.json``.

Errors to report (``shared/design/equations.md``, "Errors to report"), from the TRUE positions
(telemetry columns ``x_m, y_m``), never from estimates:

- leader L:   e_L(t) = |p_L(t) - p*(t)|, with p*(t) the leader's ``ref_x_m, ref_y_m`` columns;
- follower k: local  e_k(t) = |p_k(t) - p_{k-1}(t - T_k)|,
              global g_k(t) = |p_k(t) - p_L(t - D_k)|, D_k = T_k + T_{k-1} + ... (the cumulative
              delay along the chain to the leader; for the first follower g = e).

Rows are one per control tick of each car and are not aligned across cars (in a distributed run
every car ticks on the shared run clock at its own instants), so the predecessor's (leader's)
position at t - T is linearly interpolated in its own rows. Before its first row (t - T < t_0)
the position is extrapolated along the straight pre-roll (design notes, choice 4): p(t) =
p(t_0) + v(t_0) (cos theta(t_0), sin theta(t_0)) (t - t_0), exact for a car that drove straight
at its initial state before t = 0. Past its last row the error is NaN and left out.

Interpolation error bound: linear interpolation between samples h apart of a C^2 path errs by
at most h^2 / 8 max |p''| (per axis and in norm), with |p''|^2 = a^2 + (v w)^2 for the unicycle,
from the columns ``a_mps2, v_mps, w_radps``. At 1 kHz on the paper's circle (|p''| ~ 1 m/s^2)
this is ~1.3e-7 m; ``interp_error_bound_m`` reports the bound computed from the data (the
largest tick gap and the largest |p''| of the car(s) interpolated).

Statistics over a window [t_a, t_b] use the car's rows with t_a <= t <= t_b (inclusive), each
weighted by the time to the next row (a distributed loop may skip deadlines): RMS =
sqrt(sum(w e^2) / sum(w)), max = max(e). On a uniform grid this is the plain sample mean.
A window with no finite sample gives ``null``.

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
                         (``formation/chain_metrics.py``)
    diverged_at_s        the detection time (first row in mode 3), s; null if not diverged
    chain_position       k, the car's depth in the chain (leader 0)
    history_outcomes     reference-history insert outcomes (followers), null if not given
    loop                 per car loop:
        control_rate_hz         achieved: (ticks - 1) / (t_last - t_first) (timing table if
                                present, else telemetry), Hz
        tick_period_p50_s       median gap between consecutive telemetry rows, s
        tick_period_max_s       largest gap, s
        tick_lateness_p99_s     99th percentile of timing ``lateness_s`` (distributed only), s
        tick_lateness_max_s     max of the same, s
        deadline_misses         sum of timing ``missed`` (distributed only)
        tick_compute_p50_s      median of timing ``compute_s`` (distributed only), s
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

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.formation_graph import FormationGraph
from formation.chain_metrics import CHAIN_CAR_FIELDS, car_fields, cut_at_divergence

Table = Mapping[str, np.ndarray]
SCHEMA_VERSION = 1
BLEND_WINDOW_S: tuple[float, float] = (15.0, 20.0)
LAST_WINDOW_S = 10.0


@dataclass(frozen=True, slots=True)
class ChainCar:
    """A car's place in the chain: role, predecessor, delay T (s)."""

    car_id: str
    role: str
    follows: str | None
    delay_s: float


@dataclass(frozen=True, slots=True)
class ErrorSeries:
    """Error time series of one car, on its own telemetry times.

    Attributes
    ----------
    t_s : np.ndarray, shape (n,)
        The car's telemetry times, s.
    error_m : np.ndarray, shape (n,)
        Leader: |p_L - p*|; follower: local |p_k(t) - p_{k-1}(t - T_k)|, m (NaN where unknown).
    global_error_m : np.ndarray | None, shape (n,)
        Follower: |p_k(t) - p_L(t - D_k)|, m; None for the leader.
    interp_error_bound_m : float | None
        Bound on the interpolation error in these series, m.
    """

    t_s: np.ndarray
    error_m: np.ndarray
    global_error_m: np.ndarray | None
    interp_error_bound_m: float | None


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


def chain_info(cars: Any) -> dict[str, ChainCar]:
    """Normalise chain information and check it.

    Parameters
    ----------
    cars : mapping or iterable
        ``{car_id: info}`` or a sequence of infos, where an info is a ``CarConfig``, a
        :class:`ChainCar` or a mapping with ``role``, ``follows``, ``delay_s`` (and ``car_id``
        or ``id`` when given as a sequence: the ``cars`` list of ``scenario.resolved.json``).

    Raises
    ------
    ValueError
        No or several leaders, a follower without (or with an unknown) predecessor, a cycle, a
        negative delay.
    """
    items: Iterable[tuple[str | None, Any]]
    if isinstance(cars, Mapping):
        items = cars.items()
    else:
        items = ((None, c) for c in cars)
    out: dict[str, ChainCar] = {}
    for key, info in items:
        cid = key if key is not None else (_get(info, "car_id") or _get(info, "id"))
        if not cid:
            raise ValueError(f"chain entry without a car id: {info!r}")
        role = _get(info, "role")
        if role not in ("leader", "follower"):
            raise ValueError(f"car {cid!r}: role must be 'leader' or 'follower', got {role!r}")
        follows = _get(info, "follows") if role == "follower" else None
        delay = float(_get(info, "delay_s", 0.0) or 0.0) if role == "follower" else 0.0
        if not np.isfinite(delay) or delay < 0:
            raise ValueError(f"car {cid!r}: delay_s must be finite and >= 0, got {delay}")
        out[str(cid)] = ChainCar(str(cid), role, follows, delay)
    FormationGraph.of(out.values())  # exactly one leader, known predecessors, no cycle
    return out


def leader_id(chain: Mapping[str, ChainCar]) -> str:
    """The leader's car id."""
    return next(c.car_id for c in chain.values() if c.role == "leader")


def cumulative_delays(chain: Mapping[str, ChainCar]) -> dict[str, float]:
    """D_k per car: the sum of the delays from the car up to the leader (0 for the leader), s."""
    graph = FormationGraph.of(chain.values())
    return graph.cumulative({c.car_id: c.delay_s for c in chain.values()})


def chain_order(chain: Mapping[str, ChainCar]) -> list[str]:
    """Car ids from the leader down, by (depth, input order) (``agents.formation_graph``)."""
    return list(FormationGraph.of(chain.values()).order)


def _col(table: Table, name: str) -> np.ndarray:
    if name not in table:
        raise ValueError(f"telemetry lacks column {name!r}")
    return np.asarray(table[name], dtype=np.float64)


def true_position_at(table: Table, t_query: np.ndarray) -> np.ndarray:
    """True position of a car at arbitrary times, from its telemetry rows.

    Linear interpolation in ``t_s`` between rows; before the first row, straight-line pre-roll
    extrapolation from the first row's (x, y, theta, v) (NaN if ``theta_rad``/``v_mps`` are
    absent); NaN after the last row.

    Parameters
    ----------
    table : telemetry table with ``t_s, x_m, y_m`` (and ``theta_rad, v_mps``).
    t_query : np.ndarray, shape (n,), s.

    Returns
    -------
    np.ndarray, shape (n, 2), m.
    """
    t = _col(table, "t_s")
    x, y = _col(table, "x_m"), _col(table, "y_m")
    tq = np.asarray(t_query, dtype=np.float64)
    out = np.full((tq.size, 2), np.nan)
    if t.size == 0:
        return out
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("telemetry t_s must be strictly increasing")
    inside = (tq >= t[0]) & (tq <= t[-1])
    out[inside, 0] = np.interp(tq[inside], t, x)
    out[inside, 1] = np.interp(tq[inside], t, y)
    before = tq < t[0]
    if np.any(before) and "theta_rad" in table and "v_mps" in table:
        th0, v0 = float(table["theta_rad"][0]), float(table["v_mps"][0])
        dt = tq[before] - t[0]
        out[before, 0] = x[0] + v0 * np.cos(th0) * dt
        out[before, 1] = y[0] + v0 * np.sin(th0) * dt
    return out


def interpolation_bound(table: Table) -> float | None:
    """h_max^2 / 8 * max |p''| for linear interpolation of this car's rows, m (None if unknown)."""
    need = ("t_s", "a_mps2", "v_mps", "w_radps")
    if any(c not in table for c in need) or len(table["t_s"]) < 2:
        return None
    h = float(np.max(np.diff(np.asarray(table["t_s"], dtype=np.float64))))
    a = np.asarray(table["a_mps2"], dtype=np.float64)
    vw = np.asarray(table["v_mps"], dtype=np.float64) * np.asarray(table["w_radps"], float)
    acc = np.sqrt(a * a + vw * vw)
    if not np.any(np.isfinite(acc)):
        return None
    return h * h / 8.0 * float(np.nanmax(acc))


def error_series(telemetry: Mapping[str, Table], cars: Any) -> dict[str, ErrorSeries]:
    """Leader tracking error and follower local/global errors, per car (see module docstring).

    A car without telemetry rows (a car process that died before its first tick) has no entry;
    the errors that need its path (its followers' local errors, everyone's global errors if it
    is the leader) are NaN.
    """
    chain = chain_info(cars)
    have = {c for c in chain if c in telemetry and len(telemetry[c].get("t_s", ())) > 0}
    lead = leader_id(chain)
    dsum = cumulative_delays(chain)
    bounds = {cid: interpolation_bound(telemetry[cid]) for cid in have}
    out: dict[str, ErrorSeries] = {}
    for cid, info in chain.items():
        if cid not in have:
            continue
        tab = telemetry[cid]
        t = _col(tab, "t_s")
        p = np.column_stack([_col(tab, "x_m"), _col(tab, "y_m")])
        if info.role == "leader":
            ref = np.column_stack([_col(tab, "ref_x_m"), _col(tab, "ref_y_m")])
            out[cid] = ErrorSeries(t, np.linalg.norm(p - ref, axis=1), None, 0.0)
            continue
        pred = str(info.follows)
        nan = np.full((t.size, 2), np.nan)
        p_pred = true_position_at(telemetry[pred], t - info.delay_s) if pred in have else nan
        p_lead = true_position_at(telemetry[lead], t - dsum[cid]) if lead in have else nan
        bs = [bounds.get(pred), bounds.get(lead)]
        bound = None if any(b is None for b in bs) else max(b for b in bs if b is not None)
        out[cid] = ErrorSeries(
            t,
            np.linalg.norm(p - p_pred, axis=1),
            np.linalg.norm(p - p_lead, axis=1),
            bound,
        )
    return out


def with_error_columns(table: Table, series: ErrorSeries) -> dict[str, np.ndarray]:
    """``table`` plus ``err_local_m`` and ``err_global_m`` (NaN for the leader), same rows."""
    out = dict(table)
    out["err_local_m"] = np.asarray(series.error_m, dtype=np.float64)
    g = series.global_error_m
    out["err_global_m"] = (
        np.full(series.t_s.shape, np.nan) if g is None else np.asarray(g, dtype=np.float64)
    )
    return out


def window_stats(
    t_s: np.ndarray, e: np.ndarray, t_a: float, t_b: float
) -> tuple[float | None, float | None]:
    """(RMS, max) of the finite e over t_a <= t <= t_b, or (None, None) if there is none.

    The RMS is time-weighted: each row stands for the time until the next row (the last row for
    the median gap), so rows a distributed loop skipped do not bias it. On a uniform grid this
    is the plain sample mean.
    """
    sel = (t_s >= t_a) & (t_s <= t_b) & np.isfinite(e)
    if not np.any(sel):
        return None, None
    gaps = np.diff(t_s)
    last = float(np.median(gaps)) if gaps.size else 1.0
    w = np.append(gaps, last)[sel]
    v = e[sel]
    total = float(np.sum(w))
    ms = float(np.sum(w * v * v)) / total if total > 0 else float(np.mean(v * v))
    return float(np.sqrt(ms)), float(np.max(v))


def _pct(v: np.ndarray, q: float) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if v.size else None


def _max(v: np.ndarray) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.max(v)) if v.size else None


def _loop_metrics(tel: Table, timing: Table | None) -> dict[str, Any]:
    t = np.asarray(tel["t_s"], dtype=np.float64)
    gaps = np.diff(t)
    src_t = np.asarray(timing["t_s"], dtype=np.float64) if timing is not None else t
    span = float(src_t[-1] - src_t[0]) if src_t.size > 1 else 0.0
    out: dict[str, Any] = {
        "control_rate_hz": (src_t.size - 1) / span if span > 0 else None,
        "tick_period_p50_s": _pct(gaps, 50),
        "tick_period_max_s": _max(gaps),
        "tick_lateness_p99_s": None,
        "tick_lateness_max_s": None,
        "deadline_misses": None,
        "tick_compute_p50_s": None,
        "tick_compute_p99_s": None,
        "sample_to_actuation_p50_s": None,
        "sample_to_actuation_p99_s": None,
    }
    if timing is not None:
        def col(name: str) -> np.ndarray:
            return np.asarray(timing.get(name, np.array([])), dtype=np.float64)

        out["tick_lateness_p99_s"] = _pct(col("lateness_s"), 99)
        out["tick_lateness_max_s"] = _max(col("lateness_s"))
        missed = col("missed")
        out["deadline_misses"] = int(np.nansum(missed)) if missed.size else 0
        out["tick_compute_p50_s"] = _pct(col("compute_s"), 50)
        out["tick_compute_p99_s"] = _pct(col("compute_s"), 99)
        out["sample_to_actuation_p50_s"] = _pct(col("sample_to_actuation_s"), 50)
        out["sample_to_actuation_p99_s"] = _pct(col("sample_to_actuation_s"), 99)
    return out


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


def compute_metrics_and_series(
    telemetry: Mapping[str, Table],
    links: Mapping[tuple[str, str], Table] | None,
    cars: Any,
    eps_s: float | Mapping[str, float],
    timing: Mapping[str, Table] | None = None,
    guards: Mapping[str, Mapping[str, int]] | None = None,
    rejected: Mapping[tuple[str, str], Mapping[str, int]] | None = None,
    history_outcomes: Mapping[str, Mapping[str, int]] | None = None,
    blend_window_s: tuple[float, float] | None = BLEND_WINDOW_S,
) -> tuple[dict[str, Any], dict[str, ErrorSeries]]:
    """:func:`compute_metrics` and the error series it used (for plots)."""
    chain = chain_info(cars)
    eps_of = _eps_per_car(eps_s, chain)
    series = cut_at_divergence(error_series(telemetry, chain), telemetry)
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
            for code, name in ((0, "track"), (1, "stale"), (2, "rest"), (3, "diverged"))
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
            "loop": _loop_metrics(tel, (timing or {}).get(cid)),
            **car_fields(tel, depth[cid]),
        }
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
    return metrics, series


def compute_metrics(
    telemetry: Mapping[str, Table],
    links: Mapping[tuple[str, str], Table] | None,
    cars: Any,
    eps_s: float | Mapping[str, float],
    timing: Mapping[str, Table] | None = None,
    guards: Mapping[str, Mapping[str, int]] | None = None,
    rejected: Mapping[tuple[str, str], Mapping[str, int]] | None = None,
    history_outcomes: Mapping[str, Mapping[str, int]] | None = None,
    blend_window_s: tuple[float, float] | None = BLEND_WINDOW_S,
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

    Returns
    -------
    dict
        JSON-ready (NaN only where a value is undefined; ``write_json`` writes it as null).
    """
    return compute_metrics_and_series(
        telemetry, links, cars, eps_s, timing, guards, rejected, history_outcomes, blend_window_s
    )[0]
