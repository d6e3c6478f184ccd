"""`make bench`: every benchmark in turn (figures on stdout; none of them asserts anything).

    .venv/bin/python -m bench.all [--quick]

--quick skips the full-length distributed paper run (about 50 s of real time).
"""

from __future__ import annotations

import argparse
import subprocess
import sys

BENCHES = ["bench.bench_tick", "bench.bench_history", "bench.bench_bus", "bench.bench_rundir"]
RUNTIME = ["bench.bench_runtime"]  # tick CPU, late ticks and virtual speed vs chain
SWEEP = ["bench.bench_sweep"]  # wall time of a 3 x 3 x 3-seed sweep
SLOW = ["bench.bench_paper_e2e", *RUNTIME, *SWEEP]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="run every benchmark")
    ap.add_argument("--quick", action="store_true", help="skip the full-length distributed run")
    args = ap.parse_args(argv)
    failed = []
    for mod in BENCHES + ([] if args.quick else SLOW):
        print(f"===== {mod}", flush=True)
        if subprocess.run([sys.executable, "-m", mod]).returncode != 0:
            failed.append(mod)
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
