"""The summary table printed at the end of a run, from its ``metrics.json``."""

from __future__ import annotations

from typing import Any

from formation.analysis.chain_metrics import summary_lines
from formation.analysis.metrics_model import Metrics


def summary_table(metrics: Metrics) -> str:
    """A plain-text table of the per-car, per-link and loop metrics."""

    def f(v: Any, scale: float = 1.0, fmt: str = "{:.3g}") -> str:
        return "-" if v is None else fmt.format(v * scale)

    lines = [
        f"{'car':<8}{'role':<9}{'follows':<8}{'rms [mm]':>10}{'max [mm]':>10}"
        f"{'last10 [mm]':>12}{'global [mm]':>12}{'blend max':>10}"
        f"{'lag p99 [ms]':>13}{'late [%]':>9}",
    ]
    rt_cars = metrics.realtime.cars if metrics.realtime is not None else {}
    for cid in metrics.chain:
        c = metrics.cars[cid]
        rt = rt_cars.get(cid)
        lines.append(
            f"{cid:<8}{c.role:<9}{(c.follows or '-'):<8}"
            f"{f(c.rms_error_m, 1e3):>10}{f(c.max_error_m, 1e3):>10}"
            f"{f(c.rms_error_last10s_m, 1e3):>12}{f(c.global_rms_error_m, 1e3):>12}"
            f"{f(c.max_error_blend_m, 1e3):>10}"
            f"{f(rt.lag_p99_s if rt else None, 1e3):>13}"
            f"{f(rt.late_fraction if rt else None, 100, '{:.2f}'):>9}"
        )
    if metrics.links:
        lines.append(
            f"{'link':<14}{'samples':>8}{'lost':>6}{'rejected':>9}{'lat p50 [ms]':>13}"
            f"{'p99 [ms]':>9}{'max [ms]':>9}{'stale [s]':>10}"
        )
        for name, lk in metrics.links.items():
            lines.append(
                f"{name:<14}{lk.samples:>8}{lk.lost:>6}{lk.rejected_total or 0:>9}"
                f"{f(lk.latency_p50_s, 1e3):>13}{f(lk.latency_p99_s, 1e3):>9}"
                f"{f(lk.latency_max_s, 1e3):>9}{f(lk.stale_s):>10}"
            )

    lines += summary_lines(metrics)
    return "\n".join(lines)
