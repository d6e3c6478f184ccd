"""Wall time of a 3 x 3 x 3-seed sweep (27 one-process runs of jitter_loss.toml, 8 s each), here
with ``--jobs 2`` and through a two-worker Dask cluster on this machine, and the overhead per job.

    .venv/bin/python -m bench.bench_sweep [--jobs J] [--duration S] [--clock inprocess|virtual]
                                          [--values N] [--seeds N] [--only local|cluster]

Sweeps jitter high_s over 0 / 0.02 / 0.04 s and Bernoulli loss p over 0 / 0.05 / 0.1 (``--values
N``: N evenly spaced values of each over the same ranges), 3 seeds (``--seeds``), with ``formation
sweep`` run as a command, twice:

- local: ``--jobs J`` (default 2) job processes at a time;
- cluster: ``--scheduler`` of a ``distributed.LocalCluster`` started here with J worker
  processes of one thread each (its start is timed apart, not counted).

For each it prints the sweep's wall time, the time inside the jobs' ``formation run`` processes
(``job.json``'s ``wall_s``, summed) and the overhead per job: wall time x J job slots minus the
time inside the jobs, per job (what the executor costs around each run: starting it, and for
the cluster the scheduling and sending each run directory back). Then the cluster's extra wall
time per job over the local executor's, and whether both wrote the same results table (they
must: the same bytes). A resumed local call (every job done) is timed too. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from formation.scenario.document import packaged_scenario


def _values(lo: float, hi: float, n: int) -> str:
    return ",".join(repr(round(float(v), 10)) for v in np.linspace(lo, hi, n)) if n > 1 \
        else repr(lo)


def sweep_argv(out: Path, args: argparse.Namespace) -> list[str]:
    clock = ["--inprocess"] if args.clock == "inprocess" else ["--clock", "virtual"]
    return [sys.executable, "-m", "formation", "sweep", str(packaged_scenario("jitter_loss")),
            "--set", f"links.0.impairment.jitter.high_s={_values(0.0, 0.04, args.values)}",
            "--set", f"links.0.impairment.loss.p={_values(0.0, 0.1, args.values)}",
            "--seeds", str(args.seeds), "--duration", repr(args.duration), *clock, "--quiet",
            "--out", str(out)]


def _timed(argv: list[str]) -> tuple[int, float]:
    t0 = time.perf_counter()
    rc = subprocess.run(argv, stdin=subprocess.DEVNULL, check=False).returncode
    return rc, time.perf_counter() - t0


def _inside_s(out: Path) -> tuple[int, float]:
    """(jobs, seconds inside their formation run processes) of a sweep directory."""
    walls = [json.loads(p.read_text())["wall_s"] for p in sorted(out.glob("runs/*/job.json"))]
    return len(walls), float(sum(walls))


def _report(name: str, rc: int, wall: float, out: Path, slots: int) -> float:
    n, inside = _inside_s(out)
    per_job = (wall * slots - inside) / max(n, 1)
    print(f"  {name:8s} exit {rc}, {n} jobs, wall {wall:7.1f} s ({wall / max(n, 1):.2f} s per "
          f"job), inside the runs {inside:7.1f} s (mean {inside / max(n, 1):.2f} s), overhead "
          f"per job {per_job:.2f} s ({slots} slots)", flush=True)
    return wall


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=2, help="job slots: --jobs, and cluster workers")
    ap.add_argument("--duration", type=float, default=8.0, help="each run's length, s")
    ap.add_argument("--clock", choices=("inprocess", "virtual"), default="inprocess")
    ap.add_argument("--values", type=int, default=3, help="values of each swept path")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--only", choices=("local", "cluster"), default=None)
    args = ap.parse_args(argv)
    n_jobs = args.values * args.values * args.seeds
    print(f"{args.values} x {args.values} x {args.seeds}-seed sweep: {n_jobs} jobs "
          f"({args.clock}, {args.duration:g} s runs), {args.jobs} at a time", flush=True)
    walls: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        if args.only in (None, "local"):
            out = root / "local"
            rc, wall = _timed([*sweep_argv(out, args), "--jobs", str(args.jobs)])
            walls["local"] = _report("local", rc, wall, out, args.jobs)
            rc, resumed = _timed([*sweep_argv(out, args), "--jobs", str(args.jobs)])
            print(f"  resumed local call (every job done): {resumed:.1f} s, exit {rc}")
        if args.only in (None, "cluster"):
            from distributed import LocalCluster  # the cluster extra

            t0 = time.perf_counter()
            with LocalCluster(n_workers=args.jobs, threads_per_worker=1, processes=True,
                              dashboard_address=None, local_directory=str(root / "dask"),
                              host="127.0.0.1") as cluster:
                started = time.perf_counter() - t0
                print(f"  cluster of {args.jobs} workers at {cluster.scheduler_address} "
                      f"started in {started:.1f} s (not counted)", flush=True)
                out = root / "cluster"
                rc, wall = _timed([*sweep_argv(out, args), "--scheduler",
                                   cluster.scheduler_address])
                walls["cluster"] = _report("cluster", rc, wall, out, args.jobs)
        if len(walls) == 2:
            extra = (walls["cluster"] - walls["local"]) / n_jobs
            same = ((root / "local" / "results.parquet").read_bytes()
                    == (root / "cluster" / "results.parquet").read_bytes())
            print(f"  cluster over local: {extra:+.2f} s of wall time per job; results tables "
                  f"{'identical' if same else 'DIFFERENT'}")
    load = os.getloadavg()
    print(f"  load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
