"""Figures of a run directory (matplotlib, Agg canvas, no display, no pyplot global state).

``plot_run(run_dir)`` writes into ``<run>/figures/``:

- ``time.png``: the paper's Fig. 2 layout: x and y of every car vs time (with the leader's
  reference), the errors (leader |p_L - p*|, follower local and global), speeds v, inputs
  a = v' and w, the disturbance estimates z1 (x and y);
- ``xy.png``: the paper's Fig. 3: x-y paths of all cars with the leader's reference p*;
- ``errors_log.png``: the same errors on a log scale;
- ``latency_<src>__<dst>.png``: per link, the histogram of t_receive - t_source (ms) over the
  delivered copies, with the loss count in the title;
- ``chain_errors.png``: peak and steady errors against chain position, log scale
  (``formation/analysis/chain_metrics.py``; needs ``metrics.json``);
- ``observer.png`` when cars recorded their observer's truth (``*_true`` columns: one process
  and the virtual clock, GPI laws; ``agents/laws/gpi_truth.py``): per car (the first
  ``OBSERVER_CARS`` in chain order), the disturbance estimate z1 beside its true value, and
  |estimate - truth| of e2 and z1 on a log scale with the clutch's eps marked.

Who follows whom (for the errors) is read from ``metrics.json`` if present (a file of another
schema version is an error, ``formation.analysis.metrics_file``), else from
``scenario.resolved.json`` (its ``cars`` list), else a single car is taken as the leader.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from formation.analysis import metrics as fm
from formation.analysis.chain_metrics import cut_at_divergence, plot_chain_errors
from formation.analysis.metrics_file import read_metrics
from formation.analysis.metrics_model import Metrics
from formation.analysis.recoveries import loss_intervals
from formation.rundir.directory import RunDirectory, Table

_DPI = 110
OBSERVER_CARS = 4  # cars in observer.png
_MAX_POINTS = 4000  # per plotted line: min/max decimation keeps every spike visible


def decimate(t: np.ndarray, y: np.ndarray, max_points: int = _MAX_POINTS
             ) -> tuple[np.ndarray, np.ndarray]:
    """Envelope-preserving decimation: per bucket, the min and the max sample, in time order.

    Returns at most ``max_points`` (t, y) pairs; a series already short enough is returned as is.
    NaNs are kept out of the extrema (an all-NaN bucket stays NaN).
    """
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = t.size
    if n <= max_points:
        return t, y
    k = int(np.ceil(n / (max_points // 2)))
    m = n // k
    tb, yb = t[: m * k].reshape(m, k), y[: m * k].reshape(m, k)
    filled = np.isfinite(yb)
    lo = np.argmin(np.where(filled, yb, np.inf), axis=1)
    hi = np.argmax(np.where(filled, yb, -np.inf), axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    rows = np.arange(m)
    idx_t = np.column_stack([tb[rows, first], tb[rows, second]]).ravel()
    idx_y = np.column_stack([yb[rows, first], yb[rows, second]]).ravel()
    return np.append(idx_t, t[m * k :]), np.append(idx_y, y[m * k :])


def _save(fig: Figure, path: Path) -> Path:
    # Fixed margins: tight_layout would draw every figure twice (seconds on a busy machine).
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=_DPI)
    return path


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.array_equal(a, b, equal_nan=True))


def chain_of_run(run: RunDirectory, car_ids: Sequence[str],
                 metrics: Metrics | None = None) -> dict[str, fm.ChainCar]:
    """Chain information of a run: its metrics (read from metrics.json unless given), else
    scenario.resolved.json, else one leader."""
    met = metrics if metrics is not None else read_metrics(run)
    if met is not None:
        return fm.chain_info([fm.ChainCar(cid, c.role, c.follows, c.delay_s)
                              for cid, c in met.cars.items()])
    res = run.read_resolved()
    if res and isinstance(res.get("cars"), list):
        return fm.chain_from_json(res["cars"])
    if len(car_ids) == 1:
        return fm.chain_info([fm.ChainCar(car_ids[0], "leader", None, 0.0)])
    raise ValueError(
        f"{run.path}: cannot tell who follows whom (no metrics.json or scenario.resolved.json)"
    )


def _ordered(chain: Mapping[str, fm.ChainCar], telemetry: Mapping[str, Table]) -> list[str]:
    order = [c for c in fm.chain_order(chain) if c in telemetry]
    return order + sorted(c for c in telemetry if c not in order)


def plot_time(
    telemetry: Mapping[str, Table],
    series: Mapping[str, fm.ErrorSeries],
    order: Sequence[str],
    lead: str | None,
    path: Path,
    shade: Sequence[tuple[float, float]] = (),
) -> Path:
    """Fig. 2-like time plots (see module docstring); ``shade``: loss intervals [t0, t1], s
    (``formation.analysis.recoveries.loss_intervals``), shaded grey on every panel."""
    fig = Figure(figsize=(12, 12))
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.05, top=0.98, wspace=0.2, hspace=0.12)
    axes = fig.subplots(4, 2, sharex=True)
    panels = [
        (axes[0, 0], "x_m", "x (m)"), (axes[0, 1], "y_m", "y (m)"),
        (axes[1, 1], "v_mps", "v (m/s)"), (axes[2, 0], "a_mps2", "a = v' (m/s^2)"),
        (axes[2, 1], "w_radps", "w (rad/s)"), (axes[3, 0], "z1x", "z1 x (m/s^2)"),
        (axes[3, 1], "z1y", "z1 y (m/s^2)"),
    ]  # fmt: skip
    for cid in order:
        tab = telemetry[cid]
        for ax, col, _ in panels:
            if col in tab:
                ax.plot(*decimate(tab["t_s"], tab[col]), lw=0.9, label=cid)
        s = series.get(cid)
        if s is not None:
            label = f"{cid} |p - p*|" if s.global_error_m is None else f"{cid} local"
            axes[1, 0].plot(*decimate(s.t_s, s.error_m), lw=0.9, label=label)
            if s.global_error_m is not None and not _same(s.global_error_m, s.error_m):
                axes[1, 0].plot(*decimate(s.t_s, s.global_error_m), lw=0.7, ls="--",
                                label=f"{cid} global")
    if lead is not None and lead in telemetry:
        tab = telemetry[lead]
        for ax, col in ((axes[0, 0], "ref_x_m"), (axes[0, 1], "ref_y_m")):
            if col in tab:
                ax.plot(*decimate(tab["t_s"], tab[col]), "k:", lw=0.9, label="p*")
    axes[1, 0].set_ylabel("error (m)")
    for ax, _, ylabel in panels:
        ax.set_ylabel(ylabel)
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
        for t0, t1 in shade:
            ax.axvspan(t0, t1, color="0.5", alpha=0.2, lw=0)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=8, loc="best")
    axes[1, 0].legend(fontsize=7, loc="best")
    return _save(fig, path)


def plot_xy(telemetry: Mapping[str, Table], order: Sequence[str], lead: str | None,
            path: Path) -> Path:
    """Fig. 3-like x-y paths with the leader's reference."""
    fig = Figure(figsize=(7, 7))
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.08, top=0.97)
    ax = fig.subplots()
    if lead is not None and lead in telemetry and "ref_x_m" in telemetry[lead]:
        tab = telemetry[lead]
        step = max(1, len(tab["ref_x_m"]) // _MAX_POINTS)  # paths are smooth: plain stride
        ax.plot(tab["ref_x_m"][::step], tab["ref_y_m"][::step], "k:", lw=1.0,
                label="p* (reference)")
    for cid in order:
        tab = telemetry[cid]
        step = max(1, len(tab["x_m"]) // _MAX_POINTS)
        xs, ys = np.append(tab["x_m"][::step], tab["x_m"][-1:]), np.append(
            tab["y_m"][::step], tab["y_m"][-1:])
        (line,) = ax.plot(xs, ys, lw=2.0 if cid == lead else 1.0, label=cid)  # visible under
        if len(tab["x_m"]):
            ax.plot(tab["x_m"][0], tab["y_m"][0], "o", color=line.get_color(), ms=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def plot_errors_log(series: Mapping[str, fm.ErrorSeries], order: Sequence[str],
                    path: Path) -> Path:
    """Errors per car on a log scale (zeros are left out)."""
    fig = Figure(figsize=(10, 5))
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.11, top=0.96)
    ax = fig.subplots()
    plotted = False
    for cid in order:
        s = series.get(cid)
        if s is None:
            continue
        for e, ls, name in ((s.error_m, "-", "local" if s.global_error_m is not None else
                             "|p - p*|"), (s.global_error_m, "--", "global")):
            if e is None or (ls == "--" and _same(e, s.error_m)):  # first follower: g = e
                continue
            v = np.where(e > 0, e, np.nan)
            if np.any(np.isfinite(v)):
                ax.plot(*decimate(s.t_s, v), ls=ls, lw=0.9, label=f"{cid} {name}")
                plotted = True
    if plotted:
        ax.set_yscale("log")
        ax.legend(fontsize=8, loc="best")
    else:
        ax.text(0.5, 0.5, "no positive error samples", ha="center", transform=ax.transAxes)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("error (m)")
    ax.grid(True, which="both", alpha=0.3)
    return _save(fig, path)


def plot_latency(src: str, dst: str, table: Table, path: Path) -> Path:
    """Histogram of the link's latency t_receive - t_source over delivered copies, in ms."""
    fig = Figure(figsize=(7, 4))
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.14, top=0.91)
    ax = fig.subplots()
    t_rcv = np.asarray(table["t_receive_s"], dtype=np.float64)
    ok = (np.asarray(table["dropped"]) == 0) & np.isfinite(t_rcv)
    lat_ms = (t_rcv - np.asarray(table["t_source_s"], dtype=np.float64))[ok] * 1e3
    first = np.asarray(table["duplicate"]) == 0
    lost = int(np.sum(first & (np.asarray(table["dropped"]) != 0)))
    if lat_ms.size:
        ax.hist(lat_ms, bins=min(100, max(10, int(np.sqrt(lat_ms.size)))))
        p50, p99 = np.percentile(lat_ms, [50, 99])
        ax.axvline(p50, color="k", ls="--", lw=0.8, label=f"p50 {p50:.3f} ms")
        ax.axvline(p99, color="r", ls="--", lw=0.8, label=f"p99 {p99:.3f} ms")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no delivered samples", ha="center", transform=ax.transAxes)
    ax.set_title(f"{src} -> {dst}: {int(np.sum(first))} samples, {lost} lost")
    ax.set_xlabel("latency t_receive - t_source (ms)")
    ax.set_ylabel("copies")
    return _save(fig, path)


def plot_observer(telemetry: Mapping[str, Table], order: Sequence[str],
                  eps_s: Mapping[str, float], path: Path) -> Path | None:
    """observer.png (module docstring); None when no car has the truth columns."""
    cars = [c for c in order if fm.observer_errors(telemetry[c]) is not None][:OBSERVER_CARS]
    if not cars:
        return None
    height = 2.8 * len(cars) + 0.6  # inches: fixed margins of 0.5 (bottom) and 0.2 (top)
    fig = Figure(figsize=(12, height))
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.5 / height, top=1.0 - 0.2 / height,
                        wspace=0.2, hspace=0.3)
    axes = np.atleast_2d(fig.subplots(len(cars), 2, sharex=True))
    for row, cid in zip(axes, cars, strict=True):
        tab = telemetry[cid]
        t = np.asarray(tab["t_s"], dtype=np.float64)
        for axis, color in (("x", "C0"), ("y", "C1")):
            row[0].plot(*decimate(t, tab[f"z1{axis}"]), color=color, lw=0.9,
                        label=f"z1{axis} estimate")
            row[0].plot(*decimate(t, tab[f"z1{axis}_true"]), color=color, ls="--", lw=0.9,
                        label=f"z1{axis} true")
        row[0].set_ylabel(f"{cid}: z1 (m/s^2)")
        errors = fm.observer_errors(tab) or {}
        for name, label in (("e2_mps", "|e2 - true| (m/s)"), ("z1_mps2", "|z1 - true| (m/s^2)")):
            e = errors[name]
            row[1].plot(*decimate(t, np.where(e > 0, e, np.nan)), lw=0.9, label=label)
        row[1].set_yscale("log")
        if cid in eps_s:
            for ax in row:
                ax.axvline(eps_s[cid], color="k", ls=":", lw=0.8)
        for ax in row:
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    return _save(fig, path)


def _loss_intervals(metrics: Metrics | None) -> list[tuple[float, float]]:
    """Every car's loss intervals from its metrics (none without them)."""
    if metrics is None:
        return []
    return [iv for c in metrics.cars.values() for iv in loss_intervals(c, metrics.end_s)]


def plot_run(run_dir: str | Path) -> list[Path]:
    """Write every figure of a run directory into its ``figures/``; return their paths.

    Raises
    ------
    ValueError
        If ``run_dir`` is not a run directory (the message says what is missing), or its
        metrics.json is not one this version reads (``MetricsFileError``).
    """
    run = RunDirectory.open(run_dir)
    run.figures_dir.mkdir(exist_ok=True)
    telemetry = run.read_telemetry()
    metrics = read_metrics(run)
    chain = chain_of_run(run, list(telemetry), metrics)
    series = fm.error_series(telemetry, chain)  # cars without telemetry are left out
    series = cut_at_divergence(series, telemetry)
    lead = fm.leader_id(chain)
    order = _ordered(chain, telemetry)
    out = [
        plot_time(telemetry, series, order, lead, run.figures_dir / "time.png",
                  _loss_intervals(metrics)),
        plot_xy(telemetry, order, lead, run.figures_dir / "xy.png"),
        plot_errors_log(series, order, run.figures_dir / "errors_log.png"),
    ]
    for (src, dst), table in sorted(run.read_links().items()):
        out.append(plot_latency(src, dst, table, run.figures_dir / f"latency_{src}__{dst}.png"))
    if metrics is not None:
        chain_png = run.figures_dir / "chain_errors.png"
        if plot_chain_errors(metrics, chain_png):
            out.append(chain_png)
    eps = {cid: c.eps_s for cid, c in metrics.cars.items()} if metrics is not None else {}
    observer_png = plot_observer(telemetry, order, eps, run.figures_dir / "observer.png")
    if observer_png is not None:
        out.append(observer_png)
    return out


