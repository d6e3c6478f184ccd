"""Largest relative difference, per column, between two revisions' harness outputs.

``python -m bench.harness_compare --before REV [SCENARIO ...] [--duration S]`` runs each
scenario (default: every file in ``scenarios/``) through the one-process harness as
``formation run --inprocess`` does, once with the code of revision REV (a temporary worktree,
``bench/revisions.py``) and once with this checkout's, and prints, per scenario, every table
column whose values differ: max |a - b| / max(|a|, |b|) over the column (the column's own
scale, so a column near round-off is judged against its size, not against 1), with the number
of rows that differ. Different row counts or a NaN in one output and not the other are
reported as such. ``identical`` means bit for bit.

``--save DIR`` only writes this checkout's outputs (``DIR/<scenario>.npz``); ``--against DIR``
compares with outputs saved so. The file runs standalone (``python bench/harness_compare.py``)
with only the product on the path, which is how the other revision runs it.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]


def dump(path: Path, duration_s: float | None) -> dict[str, np.ndarray]:
    """Every table of one scenario's harness run, flattened: ``telemetry/<car>/<column>``,
    ``links/<src>__<dst>/<column>``, ``guards/<car>/<name>`` and ``history/<car>/<name>``."""
    from agents.config import with_duration
    from agents.harness import simulate
    from formation.launch.inprocess import build_links
    from formation.scenario.document import as_scenario
    from formation.scenario.faults import computer_faults

    scn = as_scenario(path)
    cfg = with_duration(scn.to_sim_config(), duration_s)
    res = simulate(cfg, build_links(scn), computer_faults(scn.faults))
    out: dict[str, np.ndarray] = {}
    for cid, table in res.telemetry.items():
        for col, v in table.items():
            out[f"telemetry/{cid}/{col}"] = np.asarray(v)
    for (src, dst), table in res.links.items():
        for col, v in table.items():
            out[f"links/{src}__{dst}/{col}"] = np.asarray(v)
    for kind, counters in (("guards", res.guards), ("history", res.history_outcomes)):
        for cid, d in counters.items():
            for name, n in d.items():
                out[f"{kind}/{cid}/{name}"] = np.asarray([n])
    return out


def save(paths: list[Path], duration_s: float | None, out_dir: Path) -> None:
    """Write each scenario's :func:`dump` to ``out_dir/<stem>.npz``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for p in paths:
        np.savez(out_dir / f"{p.stem}.npz", **dump(p, duration_s))


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> list[str]:
    """One line per column that differs (empty: bit-identical)."""
    lines = []
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            lines.append(f"{key}: only in {'after' if key not in a else 'before'}")
            continue
        x = np.asarray(a[key], dtype=np.float64)
        y = np.asarray(b[key], dtype=np.float64)
        if x.shape != y.shape:
            lines.append(f"{key}: {x.shape[0]} rows before, {y.shape[0]} after")
            continue
        if x.tobytes() == y.tobytes():
            continue
        nx, ny = np.isnan(x), np.isnan(y)
        if not np.array_equal(nx, ny):
            lines.append(f"{key}: NaN in different rows ({int(np.sum(nx != ny))})")
            continue
        ok = ~nx
        d = np.abs(x[ok] - y[ok])
        scale = max(float(np.max(np.abs(x[ok]), initial=0.0)),
                    float(np.max(np.abs(y[ok]), initial=0.0)))
        rel = float(np.max(d, initial=0.0)) / scale if scale > 0.0 else math.inf
        lines.append(f"{key}: max relative difference {rel:.3g} "
                     f"({int(np.sum(d > 0.0))} of {d.size} rows differ)")
    return lines


def _load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", type=Path)
    ap.add_argument("--duration", type=float, default=None, help="override duration_s, s")
    ap.add_argument("--before", metavar="REV", help="git revision to compare with")
    ap.add_argument("--against", type=Path, metavar="DIR", help="outputs saved by --save")
    ap.add_argument("--save", type=Path, metavar="DIR", help="only save this checkout's outputs")
    args = ap.parse_args(argv)
    paths = [p.resolve() for p in args.scenarios] or sorted((ROOT / "scenarios").glob("*.toml"))
    dur = [] if args.duration is None else ["--duration", str(args.duration)]
    if args.save is not None:
        save(paths, args.duration, args.save)
        return 0
    if (args.before is None) == (args.against is None):
        ap.error("give exactly one of --before REV, --against DIR (or --save DIR)")
    with tempfile.TemporaryDirectory(prefix="harness-compare-") as tmp:
        before_dir = args.against
        if args.before is not None:
            sys.path.insert(0, str(ROOT))
            from bench.revisions import checkout, run_script

            before_dir = Path(tmp) / "before"
            run_script(HERE, checkout(args.before),
                       [*map(str, paths), *dur, "--save", str(before_dir)])
        after_dir = Path(tmp) / "after"
        save(paths, args.duration, after_dir)
        for p in paths:
            lines = compare(_load(before_dir / f"{p.stem}.npz"), _load(after_dir / f"{p.stem}.npz"))
            print(f"{p.name}: " + ("identical" if not lines else f"{len(lines)} column(s) differ"))
            for line in lines:
                print(f"  {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
