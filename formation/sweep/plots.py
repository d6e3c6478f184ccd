"""Figures of a sweep (matplotlib, Agg canvas), drawn from ``DIR/results.parquet`` alone.

``plot_sweep(DIR)`` writes into ``DIR/figures/``:

- ``<path>.png`` for every swept path (dots replaced by ``_``): the main errors of each car
  (``METRICS``: ``cars.<id>.rms_error_m`` after the clutch and ``rms_error_last10s_m``, the steady
  part; true positions, ``formation/analysis/metrics.py``) against the swept value, one line
  per combination of the other swept values; a marker at the mean over seeds, bars from the
  smallest to the largest seed. The y axis is logarithmic when every value is > 0 and they span
  more than a decade, the x axis when every swept value is > 0 and they span two decades.
  Non-numeric values are placed at equal spacing, in the order given.
- ``heatmap.png`` when exactly two paths are swept: the mean over seeds of each car's
  ``METRICS`` over the grid (log colour scale under the same rule), values written in.

Failed jobs (``exit_code`` != 0) are left out and counted in the title; at most ``MAX_CARS``
cars get a panel: the worst ones (largest ``MAIN_METRIC`` over every successful job; a car
with no finite value counts as worst, it diverged or failed), shown in chain (column) order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure

from formation.sweep.results import read_results
from formation.sweep.spec import load_spec

MAIN_METRIC = "rms_error_m"
METRICS = (MAIN_METRIC, "rms_error_last10s_m")  # after the clutch; the steady part
MAX_CARS = 6
_DPI = 100


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)


def _log_ok(values: Sequence[float], span: float) -> bool:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return bool(v) and min(v) > 0 and max(v) / min(v) > span


def _label(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _key(v: Any) -> str:
    """Equal for equal values whatever their type on the way (0 in the spec, 0.0 in Parquet)."""
    if isinstance(v, int | float) and not isinstance(v, bool):
        return repr(float(v))
    return repr(v)


def _cars(columns: Sequence[str]) -> list[str]:
    out = []
    for c in columns:
        if c.startswith("cars.") and c.endswith("." + MAIN_METRIC):
            out.append(c[len("cars."):-len("." + MAIN_METRIC)])
    return out


def worst_cars(rows: list[dict[str, Any]], cars: Sequence[str], n: int = MAX_CARS) -> list[str]:
    """The ``n`` cars with the largest ``MAIN_METRIC`` over ``rows`` (no finite value: worst),
    in their order in ``cars``."""
    def worst(car: str) -> float:
        v = [r.get(f"cars.{car}.{MAIN_METRIC}") for r in rows]
        f = [float(x) for x in v if x is not None and math.isfinite(float(x))]
        return math.inf if len(f) < len(v) or not f else max(f)

    keep = set(sorted(cars, key=worst, reverse=True)[:n])
    return [c for c in cars if c in keep]


def _stats(rows: list[dict[str, Any]], col: str) -> tuple[float, float, float]:
    v = np.array([r[col] for r in rows if r.get(col) is not None], dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, math.nan
    return float(v.mean()), float(v.min()), float(v.max())


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=_DPI)
    return path


def _grid(fig: Figure, nrows: int, ncols: int) -> np.ndarray:
    return np.asarray(fig.subplots(nrows, ncols, squeeze=False))


def plot_vs(rows: list[dict[str, Any]], sets: list[tuple[str, list[Any]]], index: int,
            cars: list[str], failed: int, path: Path, n_cars: int = 0) -> Path:
    """Main errors of each car against swept path number ``index`` (see module docstring);
    ``n_cars``: how many cars the sweep has (the title says when only the worst are shown)."""
    name, values = sets[index]
    others = [(p, v) for i, (p, v) in enumerate(sets) if i != index]
    numeric = _numeric(values)
    xs = [float(v) for v in values] if numeric else list(range(len(values)))
    fig = Figure(figsize=(4.2 * len(cars) + 0.6, 3.4 * len(METRICS) + 0.6))
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.1, top=0.88, wspace=0.3, hspace=0.45)
    axes = _grid(fig, len(METRICS), len(cars))
    combos = _product([v for _, v in others])
    for r, metric in enumerate(METRICS):
        row_y: list[float] = []
        for c, car in enumerate(cars):
            ax = axes[r, c]
            col = f"cars.{car}.{metric}"
            for combo in combos:
                sel = [x for x in rows if all(_key(x[p]) == _key(v) for (p, _), v in
                                              zip(others, combo, strict=True))]
                m, lo, hi = (np.array(a) for a in zip(
                    *[_stats([x for x in sel if _key(x[name]) == _key(v)], col)
                      for v in values], strict=True))
                row_y += [y for y in np.concatenate([lo, hi]) if math.isfinite(y)]
                lab = ", ".join(f"{p.split('.')[-1]}={_label(v)}" for (p, _), v in
                                zip(others, combo, strict=True)) or None
                # seeds that agree: their mean can exceed their max by a rounding
                ax.errorbar(xs, m, yerr=[np.fmax(m - lo, 0.0), np.fmax(hi - m, 0.0)],
                            marker="o", ms=4, capsize=3, lw=1.0, label=lab)
            ax.set_title(f"{car}: {metric}", fontsize=9)
            ax.set_xlabel(name, fontsize=8)
            ax.set_ylabel("m", fontsize=8)
            if not numeric:
                ax.set_xticks(xs, [_label(v) for v in values])
            elif _log_ok(xs, 100.0):
                ax.set_xscale("log")
            ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3), useOffset=False)
            ax.grid(True, alpha=0.3)
            if others:
                ax.legend(fontsize=7)
        if _log_ok(row_y, 10.0):
            for ax in axes[r]:
                ax.set_yscale("log")
    note = f"; {failed} failed job(s) left out" if failed else ""
    if n_cars > len(cars):
        note += f"; the {len(cars)} worst of {n_cars} cars"
    fig.suptitle(f"errors vs {name}: mean over seeds, bars min..max{note}", fontsize=10)
    return _save(fig, path)


def plot_heatmap(rows: list[dict[str, Any]], sets: list[tuple[str, list[Any]]],
                 cars: list[str], path: Path) -> Path:
    """Mean over seeds of each car's main errors over a two-parameter grid."""
    (pa_, va), (pb, vb) = sets
    fig = Figure(figsize=(4.2 * len(cars) + 1.2, 3.6 * len(METRICS) + 0.6))
    fig.subplots_adjust(left=0.1, right=0.9, bottom=0.1, top=0.9, wspace=0.5, hspace=0.55)
    axes = _grid(fig, len(METRICS), len(cars))
    for r, metric in enumerate(METRICS):
        grids = {}
        for car in cars:
            g = np.full((len(vb), len(va)), np.nan)
            for i, b in enumerate(vb):
                for j, a in enumerate(va):
                    sel = [x for x in rows if _key(x[pa_]) == _key(a) and _key(x[pb]) == _key(b)]
                    g[i, j] = _stats(sel, f"cars.{car}.{metric}")[0]
            grids[car] = g
        finite = [x for g in grids.values() for x in g.ravel() if math.isfinite(x)]
        norm: Normalize = (LogNorm(min(finite), max(finite)) if _log_ok(finite, 10.0)
                           else Normalize(min(finite, default=0.0), max(finite, default=1.0)))
        im = None
        for c, car in enumerate(cars):
            ax, g = axes[r, c], grids[car]
            im = ax.imshow(g, origin="lower", aspect="auto", norm=norm, cmap="viridis")
            for (i, j), x in np.ndenumerate(g):
                ax.text(j, i, "-" if not math.isfinite(x) else f"{x:.3g}", ha="center",
                        va="center", fontsize=7, color="w")
            ax.set_xticks(range(len(va)), [_label(v) for v in va], fontsize=7)
            ax.set_yticks(range(len(vb)), [_label(v) for v in vb], fontsize=7)
            ax.set_xlabel(pa_, fontsize=8)
            ax.set_ylabel(pb, fontsize=8)
            ax.set_title(f"{car}: {metric}", fontsize=9)
        if im is not None:
            fig.colorbar(im, ax=list(axes[r]), label="m")
    fig.suptitle("mean over seeds", fontsize=10)
    return _save(fig, path)


def _product(lists: list[list[Any]]) -> list[tuple[Any, ...]]:
    out: list[tuple[Any, ...]] = [()]
    for values in lists:
        out = [o + (v,) for o in out for v in values]
    return out


def plot_sweep(out: str | Path) -> list[Path]:
    """Draw every figure of the sweep in ``out`` from its results; the files written."""

    out = Path(out)
    spec = load_spec(out)
    sets = [(p, list(v)) for p, v in spec["sets"]]
    try:
        table = read_results(out)
    except OSError as exc:
        raise ValueError(f"{out}: no results.parquet ({exc})") from None
    all_rows = table.to_pylist()
    rows = [r for r in all_rows if r.get("exit_code") == 0]
    all_cars = _cars(table.column_names)
    cars = worst_cars(rows, all_cars)
    figdir = out / "figures"
    figdir.mkdir(exist_ok=True)
    if not cars or not rows:
        return []
    written = [plot_vs(rows, sets, i, cars, len(all_rows) - len(rows),
                       figdir / f"{p.replace('.', '_')}.png", len(all_cars))
               for i, (p, _) in enumerate(sets)]
    if len(sets) == 2:
        written.append(plot_heatmap(rows, sets, cars, figdir / "heatmap.png"))
    return written
