"""sha256 of the one-process harness output of every shipped scenario.

``python -m bench.harness_digest [SCENARIO ...] [--duration S]`` runs each scenario (default:
every file in ``scenarios/``) through the harness exactly as ``formation run --inprocess`` does
(same links, seeds and computer faults) and prints one line per scenario: the sha256 of its
telemetry tables, of its link tables, and of its guard and history counters, each over the raw
float64 bytes in column order. Two revisions of the code whose lines are equal produce
bit-identical harness output; a refactor or a speed-up that claims "behaviour unchanged" shows
it with this command, run before and after.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _table_digest(tables: dict, h: hashlib._Hash) -> None:
    for key in sorted(tables, key=str):
        h.update(repr(key).encode())
        for col, values in tables[key].items():
            h.update(col.encode())
            h.update(np.ascontiguousarray(np.asarray(values, dtype=np.float64)).tobytes())


def digest(path: Path, duration_s: float | None) -> dict[str, str | float]:
    """The digests of one scenario's harness output (and the wall time it took, s)."""
    from agents.config import with_duration
    from agents.harness import simulate
    from formation.launch.inprocess import build_links
    from formation.scenario.document import as_scenario
    from formation.scenario.faults import computer_faults

    scn = as_scenario(path)
    cfg = with_duration(scn.to_sim_config(), duration_s)
    t0 = time.perf_counter()
    result = simulate(cfg, build_links(scn), computer_faults(scn.faults))
    wall = time.perf_counter() - t0
    out: dict[str, str | float] = {}
    for name, tables in (("telemetry", result.telemetry), ("links", result.links)):
        h = hashlib.sha256()
        _table_digest(tables, h)
        out[name] = h.hexdigest()[:16]
    counters = {"guards": result.guards, "history": result.history_outcomes}
    out["counters"] = hashlib.sha256(
        json.dumps(counters, sort_keys=True).encode()).hexdigest()[:16]
    out["wall_s"] = round(wall, 2)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", type=Path)
    ap.add_argument("--duration", type=float, default=None, help="override duration_s, s")
    args = ap.parse_args(argv)
    paths = args.scenarios or sorted((ROOT / "scenarios").glob("*.toml"))
    for p in paths:
        d = digest(p, args.duration)
        print(f"{p.name:22s} telemetry {d['telemetry']}  links {d['links']}  "
              f"counters {d['counters']}  ({d['wall_s']} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
