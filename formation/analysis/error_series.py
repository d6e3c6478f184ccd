"""Error time series of a run from its telemetry tables, and the chain they are measured along.

Errors to report (``docs/equations.md``, "Errors to report"), from the TRUE positions
(telemetry columns ``x_m, y_m``), never from estimates:

- leader L:   e_L(t) = |p_L(t) - p*(t)|, with p*(t) the leader's ``ref_x_m, ref_y_m`` columns;
- follower k: local  e_k(t) = |p_k(t) - p_{k-1}(t - T_k)|,
              global g_k(t) = |p_k(t) - p_L(t - D_k)|, D_k = T_k + T_{k-1} + ... (the cumulative
              delay along the chain to the leader; for the first follower g = e).

Rows are one per control tick of each car and are not aligned across cars (in a distributed run
every car ticks on the shared run clock at its own instants), so the predecessor's (leader's)
position at t - T is linearly interpolated in its own rows. Before its first row (t - T < t_0)
the position is extrapolated along the straight pre-roll (docs/equations.md, choice 4): p(t) =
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
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from agents.config import CarConfig
from agents.formation_graph import FormationGraph

LAST_WINDOW_S = 10.0  # the "last 10 s" of the steady errors (rms_error_last10s_m), s

Table = Mapping[str, np.ndarray]


@dataclass(frozen=True, slots=True)
class ChainCar:
    """A car's place in the chain: role, predecessor, delay T (s)."""

    car_id: str
    role: Literal["leader", "follower"]
    follows: str | None
    delay_s: float


#: What the chain functions take: ``{car_id: ChainCar}`` or a sequence of cars (the run model).
Cars = Mapping[str, ChainCar] | Iterable[CarConfig | ChainCar]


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


def chain_info(cars: Cars) -> dict[str, ChainCar]:
    """The chain of a run, checked.

    Parameters
    ----------
    cars : ``{car_id: ChainCar}``, or a sequence of ``agents.config.CarConfig`` (e.g.
        ``SimConfig.cars``) or of :class:`ChainCar`. Run-directory JSON goes through
        :func:`chain_from_json` first.

    Raises
    ------
    ValueError
        No or several leaders, a follower without (or with an unknown) predecessor, a cycle, a
        negative delay, an unknown role.
    """
    items: list[ChainCar] = []
    if isinstance(cars, Mapping):
        for cid, c in cars.items():
            if not isinstance(c, ChainCar) or c.car_id != cid:
                raise ValueError(f"chain entry {cid!r} must be a ChainCar with car_id {cid!r}")
            items.append(c)
    else:
        for c in cars:
            if isinstance(c, CarConfig):
                delay = c.delay_s if c.role == "follower" else 0.0
                items.append(ChainCar(c.car_id, c.role, c.follows, delay))
            elif isinstance(c, ChainCar):
                items.append(c)
            else:
                raise ValueError(f"chain entry must be a CarConfig or a ChainCar, got {c!r}")
    out: dict[str, ChainCar] = {}
    for c in items:
        if c.role not in ("leader", "follower"):
            raise ValueError(f"car {c.car_id!r}: role must be 'leader' or 'follower', "
                             f"got {c.role!r}")
        if c.role == "leader" and (c.follows is not None or c.delay_s != 0.0):
            c = ChainCar(c.car_id, "leader", None, 0.0)  # D_L = 0: a leader follows nobody
        if not math.isfinite(c.delay_s) or c.delay_s < 0:
            raise ValueError(f"car {c.car_id!r}: delay_s must be finite and >= 0, got {c.delay_s}")
        if c.car_id in out:
            raise ValueError(f"duplicate car id {c.car_id!r} in the chain")
        out[c.car_id] = c
    FormationGraph.of(out.values())  # exactly one leader, known predecessors, no cycle
    return out


def chain_from_json(
    cars: Mapping[str, Mapping[str, Any]] | Sequence[Mapping[str, Any]],
) -> dict[str, ChainCar]:
    """The chain from run-directory JSON, checked (see :func:`chain_info`).

    ``cars`` is the ``cars`` mapping of ``metrics.json`` (``{id: {role, follows, delay_s, ...}}``)
    or the ``cars`` list of ``scenario.resolved.json`` (entries with ``id``). A follower needs
    ``follows`` and ``delay_s``; nothing is defaulted (a leader's delay is 0 by definition).
    """
    entries: list[tuple[str, Mapping[str, Any]]] = []
    if isinstance(cars, Mapping):
        entries = [(str(k), v) for k, v in cars.items()]
    else:
        for i, rec in enumerate(cars):
            cid = rec.get("id", rec.get("car_id")) if isinstance(rec, Mapping) else None
            if not isinstance(cid, str) or not cid:
                raise ValueError(f"cars[{i}]: no car id (field 'id') in {rec!r}")
            entries.append((cid, rec))
    out: list[ChainCar] = []
    for cid, rec in entries:
        if not isinstance(rec, Mapping):
            raise ValueError(f"car {cid!r}: expected a table, got {rec!r}")
        role = rec.get("role")
        if role == "leader":
            out.append(ChainCar(cid, "leader", None, 0.0))
            continue
        if role != "follower":
            raise ValueError(f"car {cid!r}: role must be 'leader' or 'follower', got {role!r}")
        follows, delay = rec.get("follows"), rec.get("delay_s")
        if not isinstance(follows, str):
            raise ValueError(f"car {cid!r}: a follower needs 'follows' (a car id), got {follows!r}")
        if isinstance(delay, bool) or not isinstance(delay, int | float):
            raise ValueError(f"car {cid!r}: a follower needs 'delay_s' (s), got {delay!r}")
        out.append(ChainCar(cid, "follower", follows, float(delay)))
    return chain_info(out)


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


def error_series(telemetry: Mapping[str, Table], cars: Cars) -> dict[str, ErrorSeries]:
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


ERROR_COLUMNS: tuple[str, str] = ("err_local_m", "err_global_m")  # added to a car's telemetry


def with_error_columns(table: Table, series: ErrorSeries) -> dict[str, np.ndarray]:
    """``table`` plus ERROR_COLUMNS, ``err_local_m`` and ``err_global_m`` (NaN for the
    leader), same rows."""
    local, global_ = ERROR_COLUMNS
    out = dict(table)
    out[local] = np.asarray(series.error_m, dtype=np.float64)
    g = series.global_error_m
    out[global_] = (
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
