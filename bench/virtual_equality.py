"""Is a virtual-clock run complete and equal to the same scenario in one process, every time?

``python -m bench.virtual_equality [SCENARIO] [--runs N] [--duration S] [--out DIR]`` runs the
scenario once with ``--inprocess`` and N times with ``formation run --clock virtual`` (one
process per car on the embedded bus), then prints one line per run: its exit code, whether the
recorder missed any telemetry chunk, whether every table (cars, links) equals the one-process
run bit for bit, and the wall time from the launcher's start to its exit (start-up, pre-roll,
the run and the metrics included) with the speed factor simulated / wall. The default is
``scenarios/chain20.toml`` (21 car processes), 5 runs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from formation.analysis.metrics_file import read_metrics
from formation.analysis.metrics_model import DistributedRun

ROOT = Path(__file__).resolve().parents[1]


def _tables(run: Path) -> dict[str, dict[str, np.ndarray]]:
    from formation.rundir.directory import read_table

    out = {}
    for sub in ("cars", "links"):
        for p in sorted((run / sub).glob("*.parquet")):
            out[f"{sub}/{p.name}"] = read_table(p)
    return out


def differences(a: Path, b: Path) -> list[str]:
    """Tables or columns that differ between run directories a and b (empty: identical)."""
    ta, tb = _tables(a), _tables(b)
    diff = sorted(set(ta) ^ set(tb))
    for name in sorted(set(ta) & set(tb)):
        ca, cb = ta[name], tb[name]
        if set(ca) != set(cb):
            diff.append(f"{name}: columns differ")
            continue
        diff += [f"{name}:{c}" for c in ca
                 if not np.array_equal(ca[c], cb[c], equal_nan=True)]
    return diff


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", type=Path, default=ROOT / "scenarios" / "chain20.toml")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--duration", type=float, default=None, help="override duration_s, s")
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here")
    args = ap.parse_args(argv)
    base = args.out or Path(tempfile.mkdtemp(prefix="virtual-eq-"))
    base.mkdir(parents=True, exist_ok=True)
    dur = [] if args.duration is None else ["--duration", repr(args.duration)]
    cmd = [sys.executable, "-m", "formation", "run", str(args.scenario), "--quiet"]
    ref = base / "inprocess"
    subprocess.run([*cmd, "--inprocess", "--out", str(ref), *dur], check=True,
                   stdout=subprocess.DEVNULL)
    sim_s = json.loads((ref / "scenario.resolved.json").read_text())["scenario"]["duration_s"]
    ok = 0
    for i in range(args.runs):
        out = base / f"virtual-{i}"
        t0 = time.monotonic()
        rc = subprocess.run([*cmd, "--clock", "virtual", "--out", str(out), *dur],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode
        wall = time.monotonic() - t0
        m = read_metrics(out)
        missing = (m.run.missing_chunks if m is not None and isinstance(m.run, DistributedRun)
                   else "no metrics.json")
        diff = differences(out, ref)
        good = rc == 0 and missing == {} and not diff
        ok += good
        print(f"run {i + 1}: exit {rc}, missing chunks {missing}, "
              f"{'equal to --inprocess' if not diff else f'DIFFERS: {diff[:4]}'}, wall "
              f"{wall:.1f} s ({sim_s / wall:.2f}x real time)", flush=True)
    print(f"{ok} of {args.runs} complete and equal to --inprocess ({args.scenario.name}); "
          f"runs in {base}")
    return 0 if ok == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
