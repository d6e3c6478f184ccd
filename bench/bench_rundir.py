"""Cost of writing, reading, scoring and plotting a 40 s, 2-car, 1 kHz run directory.

Prints median and p99 (over repetitions) of: whole-table writes, the incremental writer's
1000-row chunk (what a recorder pays per second of a 1 kHz car), read_table, compute_metrics and
plot_run. Run: ``.venv/bin/python -m bench.bench_rundir [--reps N]``.
Sizes of real run directories against their CSV form (``bench/rundir_sizes.py``):
``.venv/bin/python -m bench.bench_rundir --sizes RUN [RUN ...] [--columns]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from formation.analysis import metrics as fm
from formation.analysis import plots
from formation.analysis.metrics_file import load_metrics, write_metrics
from formation.analysis.metrics_model import InprocessRun, Metrics
from formation.analysis.recoveries import recovery_verdict
from formation.rundir import directory as rd


def _tables(duration_s: float = 40.0, rate_hz: float = 1000.0) -> dict[str, dict]:
    t = np.arange(round(duration_s * rate_hz)) / rate_hz
    rng = np.random.default_rng(0)
    out = {}
    for cid, delay in (("leader", 0.0), ("f1", 0.5)):
        # smooth signals with full mantissas, like real telemetry (noise would cost the
        # plotter far more than a real run does)
        tab = {c: rng.uniform(0.5, 2) * np.sin(rng.uniform(0.1, 3) * t + rng.uniform(0, 6))
               for c in rd.TELEMETRY_COLUMNS}
        tab["t_s"] = t
        tab["x_m"], tab["y_m"] = 4 * np.cos(0.5 * (t - delay)), 4 * np.sin(0.5 * (t - delay))
        tab["ref_x_m"], tab["ref_y_m"] = 4 * np.cos(0.5 * t), 4 * np.sin(0.5 * t)
        for c in ("mode", "stale", "guard_s_min", "guard_reversal", "guard_saturation"):
            tab[c] = np.zeros(t.size)
        out[cid] = tab
    return out


def _link(duration_s: float = 40.0, rate_hz: float = 100.0) -> dict:
    ts = np.arange(round(duration_s * rate_hz)) / rate_hz
    n = ts.size
    return dict(seq=np.arange(n), t_source_s=ts, t_arrival_s=ts, injected_delay_s=np.zeros(n),
                t_receive_s=ts + 1e-4, dropped=np.zeros(n), duplicate=np.zeros(n))


def _stats(xs: list[float]) -> str:
    a = np.asarray(xs)
    return f"median {np.median(a) * 1e3:9.2f} ms   p99 {np.percentile(a, 99) * 1e3:9.2f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--inprocess", action="store_true",
                    help="also time run_inprocess on the paper scenario (40 s, real harness)")
    ap.add_argument("--sizes", nargs="+", metavar="RUN", default=None,
                    help="only report the sizes of these run directories against CSV")
    ap.add_argument("--columns", action="store_true", help="with --sizes: per-column bytes")
    args = ap.parse_args()
    if args.sizes:
        from bench.rundir_sizes import report

        for run_dir in args.sizes:
            print("\n".join(report(run_dir, args.columns)[0]))
        return
    tables, link = _tables(), _link()
    chain = [fm.ChainCar("leader", "leader", None, 0.0),
             fm.ChainCar("f1", "follower", "leader", 0.5)]
    res: dict[str, list[float]] = {k: [] for k in ("write", "read", "metrics", "plots")}
    chunk_times: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.reps):
            run = rd.RunDirectory(Path(tmp) / f"run{r}")
            t0 = time.perf_counter()
            for cid, tab in tables.items():
                run.write_telemetry(cid, tab)
            run.write_link("leader", "f1", link)
            t1 = time.perf_counter()
            tel, links = run.read_telemetry(), run.read_links()
            t2 = time.perf_counter()
            tm = fm.compute_metrics(tel, links, chain, eps_s=2.5, blend_window_s=(15.0, 20.0))
            m = Metrics.assemble(tm, run=InprocessRun(),
                                 recovery=recovery_verdict(tm.cars, 40.0))
            write_metrics(run, m)
            t3 = time.perf_counter()
            plots.plot_run(run.path)
            t4 = time.perf_counter()
            for k, v in zip(res, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                res[k].append(v)
            with rd.TableWriter(Path(tmp) / f"inc{r}.parquet", rd.TELEMETRY_COLUMNS, 1000) as w:
                tab = tables["f1"]
                for i in range(0, len(tab["t_s"]), 1000):
                    chunk = {c: v[i : i + 1000] for c, v in tab.items()}
                    s = time.perf_counter()
                    w.append_columns(chunk)  # flush_every = 1000: formats and writes here
                    chunk_times.append(time.perf_counter() - s)
    rows = sum(len(t["t_s"]) for t in tables.values())
    print(f"40 s x 2 cars at 1 kHz ({rows} telemetry rows, {len(link['seq'])} link rows), "
          f"{args.reps} reps")
    print(f"  write tables (cars + link)  {_stats(res['write'])}")
    print(f"  read tables                 {_stats(res['read'])}")
    print(f"  compute + write metrics     {_stats(res['metrics'])}")
    print(f"  plot_run (4 figures)        {_stats(res['plots'])}")
    print(f"  one 1000-row chunk (1 s of one car) {_stats(chunk_times)}")
    if args.inprocess:
        from formation.launch.inprocess import run_inprocess
        from formation.scenario.document import packaged_scenario

        with tempfile.TemporaryDirectory() as tmp:
            out = run_inprocess(packaged_scenario("paper"), Path(tmp) / "run")
            wall = load_metrics(out).run.model_dump()
        print("  run_inprocess paper 40 s: " + ", ".join(
            f"{k} {v:.2f} s" for k, v in wall.items() if isinstance(v, float)))


if __name__ == "__main__":
    main()
