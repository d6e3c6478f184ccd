"""Wall time of a 3 x 3 x 3-seed sweep (27 one-process runs of jitter_loss.toml, 8 s each).

    .venv/bin/python -m bench.bench_sweep [--jobs J] [--duration S] [--clock inprocess|virtual]

Sweeps jitter high_s over 0 / 0.02 / 0.04 s and Bernoulli loss p over 0 / 0.05 / 0.1, 3 seeds,
with ``formation sweep`` (separate processes, ``--jobs`` at a time), and prints the wall time of
the whole sweep, per job, and the results table's shape. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq

from formation.cli.app import main as formation_main
from formation.scenario.document import packaged_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--clock", choices=("inprocess", "virtual"), default="inprocess")
    args = ap.parse_args()
    clock = ["--inprocess"] if args.clock == "inprocess" else ["--clock", "virtual"]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "sweep"
        argv = ["sweep", str(packaged_scenario("jitter_loss")),
                "--set", "links.0.impairment.jitter.high_s=0,0.02,0.04",
                "--set", "links.0.impairment.loss.p=0,0.05,0.1", "--seeds", "3",
                "--duration", str(args.duration), *clock, "--jobs", str(args.jobs),
                "--quiet", "--out", str(out)]
        t0 = time.perf_counter()
        rc = formation_main(argv)
        wall = time.perf_counter() - t0
        rows = pq.read_table(out / "results.parquet").num_rows if rc == 0 else 0
        t1 = time.perf_counter()
        formation_main(argv)  # resumed: every job already done
        resumed = time.perf_counter() - t1
    load = os.getloadavg()
    print(f"3 x 3 x 3-seed sweep ({args.clock}, {args.duration:g} s runs, --jobs {args.jobs}): "
          f"exit {rc}, {rows} rows, wall {wall:.1f} s ({wall / 27:.2f} s per job); "
          f"resumed call {resumed:.1f} s; load average {load[0]:.2f}")


if __name__ == "__main__":
    main()
