"""Divergence and chain metrics of a run (hooked into ``formation/analysis/metrics.py``, the summary
and the figures with a few lines each).

Divergence: a car's telemetry rows carry mode 3 (``agents.control_output.MODE_DIVERGED``) from
the tick at which it left its envelope (``agents.config.DivergenceOptions``) on. The car's
``diverged`` is true when any row has mode 3, ``diverged_at_s`` is the time of the first such
row (null otherwise). The error series of a diverged car are cut (NaN) from that time on, so
every error figure reported for it stops growing at detection: what follows is braking to rest,
not tracking.

Chain metrics, per car (``chain_position`` k = depth, the leader 0): the peak local error after
the clutch (``max_error_m``), its ratio to the predecessor's peak (``peak_error_ratio``, null
for F1 whose predecessor's error is the leader's tracking error), the steady local and global
errors (RMS over the last 10 s, ``rms_error_last10s_m``, ``global_rms_error_last10s_m``). The
figure ``figures/chain_errors.png`` plots them against k on a log scale.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.control_output import MODE_DIVERGED
from formation.analysis.error_series import LAST_WINDOW_S
from formation.analysis.metrics_model import CarMetrics, TableMetrics


def divergence(table: Mapping[str, np.ndarray]) -> tuple[bool, float | None]:
    """(diverged, first time in mode 3 in s or None) of one car's telemetry table."""
    mode = table.get("mode")
    t = table.get("t_s")
    if mode is None or t is None:
        return False, None
    hit = np.flatnonzero(np.asarray(mode) == MODE_DIVERGED)
    if hit.size == 0:
        return False, None
    return True, float(np.asarray(t)[hit[0]])


def cut_at_divergence(series: Mapping[str, Any], telemetry: Mapping[str, Mapping[str, np.ndarray]]
                      ) -> dict[str, Any]:
    """The error series with every value at or after a car's detection time set to NaN."""
    out: dict[str, Any] = {}
    for cid, s in series.items():
        div, t_div = divergence(telemetry.get(cid, {}))
        if not div:
            out[cid] = s
            continue
        # t_div is set when diverged:
        keep = np.asarray(s.t_s) < float(t_div)  # type: ignore[arg-type]
        err = np.where(keep, s.error_m, np.nan)
        g = None if s.global_error_m is None else np.where(keep, s.global_error_m, np.nan)
        out[cid] = replace(s, error_m=err, global_error_m=g)
    return out


def car_fields(table: Mapping[str, np.ndarray] | None, depth: int) -> dict[str, Any]:
    """``diverged``, ``diverged_at_s`` and ``chain_position`` of one car (`CarMetrics`)."""
    div, t_div = divergence(table or {})
    return {"diverged": div, "diverged_at_s": t_div, "chain_position": int(depth)}


def diverged_cars(metrics: TableMetrics) -> list[tuple[str, float]]:
    """(car, detection time) of every diverged car, in chain order."""
    return [(cid, c.diverged_at_s) for cid in metrics.chain
            if (c := metrics.cars[cid]).diverged and c.diverged_at_s is not None]


def _last_window_disturbed(car: CarMetrics) -> bool:
    """A loss event (``recoveries``) overlaps the car's last LAST_WINDOW_S seconds: from its loss to
    the time it was back within 1 mm (to the end when it never was)."""
    t_end = car.t_end_s
    if t_end is None:
        return False
    for r in car.recoveries or []:
        back, t1mm = r.returned_s, r.time_to_1mm_s
        until = t_end if back is None or t1mm is None else back + t1mm
        if until > t_end - LAST_WINDOW_S:
            return True
    return False


def summary_lines(metrics: TableMetrics) -> list[str]:
    """The chain table (k, peak, ratio, steady local/global, divergence) and divergence lines."""

    def f(v: Any, scale: float = 1.0, fmt: str = "{:.3g}") -> str:
        return "-" if v is None else fmt.format(v * scale)

    lines = [f"{'car':<8}{'k':>4}{'peak [mm]':>11}{'ratio':>8}{'steady local [m]':>18}"
             f"{'steady global [m]':>19}  diverged"]
    unsteady = []
    for cid in metrics.chain:
        c = metrics.cars[cid]
        mark = "*" if _last_window_disturbed(c) else " "
        if mark == "*":
            unsteady.append(cid)
        lines.append(
            f"{cid:<8}{f(c.chain_position, 1, '{:.0f}'):>4}"
            f"{f(c.max_error_m, 1e3):>11}{f(c.peak_error_ratio, 1, '{:.3f}'):>8}"
            f"{f(c.rms_error_last10s_m, 1, '{:.3e}'):>17}{mark}"
            f"{f(c.global_rms_error_last10s_m, 1, '{:.3e}'):>19}  "
            + (f"at {c.diverged_at_s:.3f} s" if c.diverged and c.diverged_at_s is not None
               else "no")
        )
    if unsteady:
        lines.append(f"(*) {', '.join(unsteady)}: the last {LAST_WINDOW_S:g} s include a loss "
                     "or its recovery, so the steady errors above are not a steady state")
    for cid, t in diverged_cars(metrics):
        lines.append(f"DIVERGED: {cid} left its envelope at t = {t:.3f} s and was braked to "
                     "rest; its errors are reported up to that time only")
    return lines


def plot_chain_errors(metrics: TableMetrics, path: Path) -> bool:
    """Peak and steady errors against chain position (log scale); False if < 1 follower."""
    rows = [(c.chain_position, c) for cid in metrics.chain
            if (c := metrics.cars[cid]).role == "follower"]
    if not rows:
        return False
    # lazy: matplotlib only when a figure is drawn
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    k = np.array([r[0] for r in rows], dtype=float)

    def col(name: str) -> np.ndarray:
        return np.array([np.nan if (v := getattr(r[1], name)) is None else v for r in rows],
                        dtype=float)

    fig = Figure(figsize=(7.5, 4.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name, label, style in (
        ("max_error_m", "peak local error after the clutch", "o-"),
        ("rms_error_last10s_m", "steady local error (RMS last 10 s)", "s-"),
        ("global_rms_error_last10s_m", "steady global error (RMS last 10 s)", "^-"),
    ):
        v = col(name)
        ok = np.isfinite(v) & (v > 0)
        if np.any(ok):
            ax.semilogy(k[ok], v[ok], style, ms=3, label=label)
    div = [r[0] for r in rows if r[1].diverged]
    if div:
        ax.axvline(min(div), color="r", lw=0.8, label=f"first diverged car (k = {min(div)})")
    ax.set_xlabel("chain position k")
    ax.set_ylabel("error [m]")
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[1]:  # nothing plotted when every error is zero or NaN
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return True
