"""The laws side by side: a table and a figure from a sweep over a car's control law.

    formation sweep scenarios/jitter_loss.toml --inprocess --seeds 3 --jobs 2 \\
        --set cars.F1.controller.law=gpi,kanayama,dfl_pd,desai \\
        --set links.0.impairment.jitter.high_s=0,0.04,0.08 \\
        --set links.0.impairment.loss.p=0,0.1,0.3 --out sweeps/laws-paper
    python -m bench.compare_laws sweeps/laws-paper

reads the sweep directory (``formation.open_sweep``: its results and each job's run directory)
and writes ``DIR/compare_laws.md`` (also printed) and ``DIR/figures/compare_laws.png``. The
swept path that ends in ``controller.law`` names the law; every other swept path (seeds aside)
is the impairment level. Per law and level, over the seeds (mean, and the worst in brackets),
for one car (``--car``; default the last car of the chain):

- steady: ``rms_error_last10s_m``, the RMS of its local error over the last 10 s, m;
- peak: ``max_error_m``, the largest local error after its clutch epsilon, m;
- effort: the RMS over the whole run of its true acceleration |p''| = sqrt(a^2 + (v w)^2) from
  its telemetry (a the commanded v', w the turn rate, v the speed), m/s^2: the start-up and the
  corrections after a loss are where laws differ (on a steady path every law needs the path's
  own acceleration);
- diverged: the seeds in which any car diverged or the job failed, of the seeds run;
- unrecovered: the seeds whose run ended with exit code 5 (a car not back within 1 mm after a
  loss, ``formation/analysis/recoveries.py``), counted in the other figures.

A diverged run's errors are those up to its divergence (``metrics.json``); it is counted, and
left out of the means.
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

import formation

METRICS = (("steady", "steady error (m)"), ("peak", "peak error (m)"),
           ("effort", "effort: RMS |p''| (m/s^2)"), ("diverged", "diverged runs"))


def _level(values: dict[str, Any]) -> str:
    if not values:
        return "-"
    return ", ".join(f"{k.rsplit('.', 2)[-2] if k.endswith(('.p', '.high_s')) else k}="
                     f"{v}" for k, v in values.items())


def _effort(table: Any) -> float:
    t = np.asarray(table["t_s"], dtype=np.float64)
    a = np.asarray(table["a_mps2"], dtype=np.float64)
    v = np.asarray(table["v_mps"], dtype=np.float64)
    w = np.asarray(table["w_radps"], dtype=np.float64)
    sel = (t >= 0.0) & np.isfinite(a) & np.isfinite(w) & (np.asarray(table["mode"]) != 3)
    return float(np.sqrt(np.mean(a[sel] ** 2 + (v[sel] * w[sel]) ** 2))) if sel.any() else math.nan


def collect(sweep_dir: Path, car: str | None) -> tuple[list[str], list[str], dict[Any, Any], str]:
    """(laws, levels, rows[(law, level)] -> list of per-seed dicts, the car)."""
    sweep = formation.open_sweep(sweep_dir)
    paths = [p for p, _ in sweep.spec["sets"]]
    law_path = next((p for p in paths if p.endswith("controller.law")), None)
    if law_path is None:
        raise SystemExit(f"{sweep_dir}: no swept path ends in controller.law ({paths})")
    others = [p for p in paths if p != law_path]
    laws: list[str] = [str(v) for p, vals in sweep.spec["sets"] if p == law_path for v in vals]
    levels: list[str] = []
    rows: dict[tuple[str, str], list[dict[str, float]]] = defaultdict(list)
    res = sweep.results.to_pylist()
    who = car
    for r in res:
        level = _level({p: r[p] for p in others})
        if level not in levels:
            levels.append(level)
        run = sweep.run(r["job"])
        try:
            m = run.metrics
        except Exception:  # noqa: BLE001 - a job without metrics counts as diverged
            m = None
        if m is None or r["exit_code"] not in (0, 5):
            rows[(str(r[law_path]), level)].append({"diverged": 1.0})
            continue
        who = who or m.chain[-1]
        c = m.cars[who]
        diverged = any(x.diverged for x in m.cars.values())
        rows[(str(r[law_path]), level)].append({
            "steady": math.nan if c.rms_error_last10s_m is None else c.rms_error_last10s_m,
            "peak": math.nan if c.max_error_m is None else c.max_error_m,
            "effort": _effort(run.telemetry(who)),
            "diverged": float(diverged),
            "unrecovered": float(r["exit_code"] == 5)})
    return laws, levels, rows, who or "-"


def summarise(seeds: list[dict[str, float]], key: str) -> tuple[float, float]:
    """(mean, worst) over the seeds that did not diverge; diverged: (count, runs)."""
    if key == "diverged":
        return sum(s["diverged"] for s in seeds), float(len(seeds))
    v = [s[key] for s in seeds if not s["diverged"] and math.isfinite(s.get(key, math.nan))]
    return (float(np.mean(v)), float(np.max(v))) if v else (math.nan, math.nan)


def table(laws: list[str], levels: list[str], rows: dict[Any, Any], car: str) -> str:
    out = [f"car {car}: mean over the seeds that did not diverge (their worst)", "",
           "| level | law | steady (mm) | peak (mm) | effort (m/s^2) | diverged | unrecovered |",
           "|---|---|---|---|---|---|---|"]
    for level in levels:
        for law in laws:
            seeds = rows.get((law, level), [])
            if not seeds:
                continue
            cells = []
            for key, scale in (("steady", 1e3), ("peak", 1e3), ("effort", 1.0)):
                mean, worst = summarise(seeds, key)
                cells.append("-" if math.isnan(mean) else f"{mean * scale:.3g} "
                             f"({worst * scale:.3g})")
            n_div, n = summarise(seeds, "diverged")
            n_unrec = sum(s.get("unrecovered", 0.0) for s in seeds)
            out.append(f"| {level} | {law} | {' | '.join(cells)} | {int(n_div)}/{int(n)} | "
                       f"{int(n_unrec)}/{int(n)} |")
    return "\n".join(out) + "\n"


def figure(laws: list[str], levels: list[str], rows: dict[Any, Any], car: str,
           path: Path) -> Path:
    fig = Figure(figsize=(max(9.0, 1.1 * len(levels) + 4), 8))
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.16, top=0.94, hspace=0.3, wspace=0.3)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    x = np.arange(len(levels))
    for i, law in enumerate(laws):
        dx = (i - (len(laws) - 1) / 2) * 0.08
        for ax, (key, _) in zip(axes, METRICS, strict=True):
            mean, lo, hi = [], [], []
            for level in levels:
                seeds = rows.get((law, level), [])
                if key == "diverged":
                    n_div, n = summarise(seeds, key) if seeds else (math.nan, 1.0)
                    mean.append(n_div / n)
                    lo.append(mean[-1])
                    hi.append(mean[-1])
                    continue
                ok = [s[key] for s in seeds if not s["diverged"]
                      and math.isfinite(s.get(key, math.nan))]
                mean.append(float(np.mean(ok)) if ok else math.nan)
                lo.append(min(ok) if ok else math.nan)
                hi.append(max(ok) if ok else math.nan)
            m, lo_a, hi_a = np.array(mean), np.array(lo), np.array(hi)
            ax.errorbar(x + dx, m, yerr=[np.fmax(m - lo_a, 0.0), np.fmax(hi_a - m, 0.0)],
                        marker="o", ms=4, capsize=2,
                        lw=1.0, label=law)
    for ax, (key, label) in zip(axes, METRICS, strict=True):
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        if key == "diverged":
            ax.set_ylim(-0.05, 1.05)
            continue
        lo, hi = ax.dataLim.intervaly
        if np.isfinite(lo) and np.isfinite(hi) and lo > 0 and hi > 10.0 * lo:  # a decade apart
            ax.set_yscale("log")
    for ax in axes:
        ax.set_xlim(-0.5, len(levels) - 0.5)
    for ax in axes[2:]:
        ax.set_xticks(x, levels if len(levels) > 1 else ["(one level)"], rotation=30,
                      ha="right", fontsize=8)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"control laws side by side: car {car}; markers: mean over seeds, bars: "
                 "their range", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path, help="a sweep directory (formation sweep --out)")
    ap.add_argument("--car", default=None, help="the car compared (default: the chain's last)")
    args = ap.parse_args(argv)
    laws, levels, rows, car = collect(args.sweep, args.car)
    text = table(laws, levels, rows, car)
    (args.sweep / "compare_laws.md").write_text(text, encoding="utf-8")
    print(text, end="")
    print(figure(laws, levels, rows, car, args.sweep / "figures" / "compare_laws.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
