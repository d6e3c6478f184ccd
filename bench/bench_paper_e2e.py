"""Full-length paper scenario, distributed (one process per car on Zenoh) versus one process.

    .venv/bin/python -m bench.bench_paper_e2e [--scenario scenarios/paper.toml] [--out DIR]

Runs ``formation run SCENARIO`` (real processes, the embedded router, real time: about 45 s for
the paper's 40 s) and ``formation run SCENARIO --inprocess`` (the harness, simulated time), then
prints the per-car metrics side by side with the loop timing and the link latency of the
distributed run. Both run directories are kept (``--out``, default a temporary folder).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from formation.analysis.metrics_file import load_metrics
from formation.analysis.metrics_model import Metrics

ROOT = Path(__file__).resolve().parents[1]


def _run(scenario: Path, out: Path, inprocess: bool) -> tuple[Metrics, float]:
    cmd = [sys.executable, "-m", "formation", "run", str(scenario), "--out", str(out), "--quiet"]
    if inprocess:
        cmd.append("--inprocess")
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return load_metrics(out), wall


def _mm(v: Any) -> str:
    return "-" if v is None else f"{1e3 * v:.4g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper.toml")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    base = args.out or Path(tempfile.mkdtemp(prefix="bench-e2e-"))
    dist, wall_d = _run(args.scenario, base / "distributed", inprocess=False)
    one, wall_1 = _run(args.scenario, base / "inprocess", inprocess=True)
    print(f"scenario {args.scenario.name}: distributed {wall_d:.1f} s wall, "
          f"one process {wall_1:.1f} s wall; run directories in {base}")
    fields = [
        ("rms_error_m", "rms [eps,end] mm"), ("max_error_m", "max [eps,end] mm"),
        ("rms_error_last10s_m", "rms last 10 s mm"), ("max_error_blend_m", "max blend mm"),
        ("global_rms_error_m", "global rms mm"),
    ]
    print(f"{'car':<6}{'metric':<20}{'distributed':>14}{'one process':>14}")
    for cid in dist.chain:
        for key, label in fields:
            print(f"{cid:<6}{label:<20}{_mm(getattr(dist.cars[cid], key)):>14}"
                  f"{_mm(getattr(one.cars[cid], key)):>14}")
    print("loop timing (distributed):")
    rt_cars = dist.realtime.cars if dist.realtime is not None else {}
    for cid in dist.chain:
        lp, rt = dist.cars[cid].loop, rt_cars.get(cid)
        print(f"  {cid}: lag p99 {_mm(rt.lag_p99_s if rt else None)} ms, late ticks "
              f"{rt.late_ticks if rt else None}, compute p50 "
              f"{1e6 * ((lp.tick_compute_p50_s if lp else None) or 0):.1f} us, "
              f"sample-to-actuation p99 "
              f"{1e6 * ((lp.sample_to_actuation_p99_s if lp else None) or 0):.1f} us")
    print("links (distributed):")
    for name, lk in dist.links.items():
        print(f"  {name}: samples {lk.samples}, lost {lk.lost}, latency p50/p99/max "
              f"{_mm(lk.latency_p50_s)}/{_mm(lk.latency_p99_s)}/{_mm(lk.latency_max_s)}"
              f" ms, bus p50 {_mm(lk.bus_latency_p50_s)} ms, stale {lk.stale_s} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
