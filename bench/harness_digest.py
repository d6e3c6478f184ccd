"""sha256 of the one-process harness output of every shipped scenario.

``python -m bench.harness_digest [SCENARIO ...] [--duration S]`` runs each scenario (default:
every file in ``scenarios/``) through the harness exactly as ``formation run --inprocess`` does
(same links, seeds and computer faults) and prints one line per scenario: the sha256 of its
telemetry tables, of its link tables, and of its guard and history counters, each over the raw
float64 bytes in column order. Two revisions of the code whose lines are equal produce
bit-identical harness output; a refactor or a speed-up that claims "behaviour unchanged" shows
it with this command, run before and after.

``--columns C1,C2,...`` hashes only those telemetry columns, in that order (every car has
them): a revision that adds columns shows that the ones it kept are unchanged, e.g.
``--columns original`` (:data:`ORIGINAL_COLUMNS`, the 25 columns the telemetry had before the
``catchup`` flag and the laws' own columns).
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
ORIGINAL_COLUMNS: tuple[str, ...] = (
    "t_s", "x_m", "y_m", "theta_rad", "v_mps", "x_meas_m", "y_meas_m",
    "e1x_hat", "e1y_hat", "e2x_hat", "e2y_hat", "z1x", "z1y", "a_mps2", "w_radps",
    "ref_x_m", "ref_y_m", "ref_dx_mps", "ref_dy_mps", "clutch", "mode", "stale",
    "guard_s_min", "guard_reversal", "guard_saturation",
)


def _table_digest(tables: dict, h: hashlib._Hash,
                  columns: tuple[str, ...] | None = None) -> None:
    for key in sorted(tables, key=str):
        h.update(repr(key).encode())
        table = tables[key]
        for col in table if columns is None else columns:
            h.update(col.encode())
            h.update(np.ascontiguousarray(np.asarray(table[col], dtype=np.float64)).tobytes())


def digest(path: Path, duration_s: float | None,
           columns: tuple[str, ...] | None = None) -> dict[str, str | float]:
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
        _table_digest(tables, h, columns if name == "telemetry" else None)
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
    ap.add_argument("--columns", default=None,
                    help="hash only these telemetry columns, comma-separated, in this order "
                         "('original': the 25 columns of ORIGINAL_COLUMNS)")
    args = ap.parse_args(argv)
    columns = None
    if args.columns is not None:
        columns = (ORIGINAL_COLUMNS if args.columns == "original"
                   else tuple(c.strip() for c in args.columns.split(",") if c.strip()))
    paths = args.scenarios or sorted((ROOT / "scenarios").glob("*.toml"))
    for p in paths:
        d = digest(p, args.duration, columns)
        print(f"{p.name:22s} telemetry {d['telemetry']}  links {d['links']}  "
              f"counters {d['counters']}  ({d['wall_s']} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
