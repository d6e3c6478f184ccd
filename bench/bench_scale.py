"""Scale benchmarks: long chains, large sweeps, memory, and the RSS of each kind of process.

    .venv/bin/python -m bench.bench_scale chain  [--chains 1,5,20,50,100,200] [--duration 40]
        [--clock inprocess,virtual] [--before REV] [--figure PATH]
    .venv/bin/python -m bench.bench_scale sweep  [--seeds 100] [--levels 10] [--duration 10]
        [--before REV]
    .venv/bin/python -m bench.bench_scale memory [--chains 20,100] [--duration 40] [--before REV]
    .venv/bin/python -m bench.bench_scale rss    [--scenario paper,chain20] [--duration 10]
        [--before REV]

- ``chain``: wall time of an n-follower chain built by ``formation scenario chain n --base
  scenarios/chain20.toml``, for each n: ``inprocess`` times ``agents.harness.simulate`` alone
  (as ``formation run --inprocess`` calls it); ``virtual`` times the whole ``formation run
  --clock virtual`` (start-up, the run and its metrics). ``--figure`` draws wall time against
  chain length, one line per clock and revision.
- ``sweep``: one process runs the jobs of ``formation sweep scenarios/jitter_loss.toml`` (the
  paper pair over its lossy, jittered link) with ``--set links.0.impairment.jitter.high_s`` at
  ``--levels`` values from 0 to 40 ms and ``--seeds`` seeds: seeds x levels harness runs of
  ``--duration`` s, one after the other; prints the total wall time and the time per job.
- ``memory``: peak RSS (``ru_maxrss``) of one process that runs the harness on an n-follower
  chain, keeping its tables, and, where the revision has one, streaming them to a sink that
  drops them (``simulate(..., sink=)``): memory bounded by the chain.
- ``rss``: the peak resident memory (VmHWM) of each kind of process of a distributed run in
  real time (car, recorder, router, launcher), largest over the processes of that kind.

Every measurement runs in a fresh interpreter started from this file with the product code of
the revision measured (``bench/revisions.py``): ``--before REV`` measures REV and this checkout
in turn, by the same code. Nothing is asserted; figures depend on the machine's load (the
output starts with the load average).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]


# ------------------------------------------------------------------ in the measured interpreter
def _chain_file(n: int, out: Path) -> Path:
    """``formation scenario chain n --base scenarios/chain20.toml`` of the code on the path."""
    path = out / f"chain{n}.toml"
    subprocess.run([sys.executable, "-m", "formation", "scenario", "chain", str(n), "--base",
                    "scenarios/chain20.toml", "-o", str(path)], check=True)
    return path


def _simulate(path: Path, duration_s: float, sink: object | None = None) -> float:
    """Wall time (s) of the harness on one scenario file, as ``formation run --inprocess``."""
    from agents.config import with_duration
    from agents.harness import simulate
    from formation.launch.inprocess import build_links
    from formation.scenario.document import as_scenario
    from formation.scenario.faults import computer_faults

    scn = as_scenario(path)
    cfg = with_duration(scn.to_sim_config(), duration_s)
    kw = {} if sink is None else {"sink": sink}
    t0 = time.perf_counter()
    simulate(cfg, build_links(scn), computer_faults(scn.faults), **kw)
    return time.perf_counter() - t0


class _Drop:
    """A table sink that drops every block."""

    def telemetry(self, car_id: str, block: object) -> None:
        """Drop it."""

    def link(self, key: object, block: object) -> None:
        """Drop it."""


def one_chain(n: int, duration_s: float, clock: str) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-chain-") as tmp:
        path = _chain_file(n, Path(tmp))
        code = 0
        if clock == "inprocess":
            wall = _simulate(path, duration_s)
        else:
            t0 = time.perf_counter()
            code = subprocess.run([sys.executable, "-m", "formation", "run", str(path), "--clock",
                            "virtual", "--duration", str(duration_s), "--quiet", "--out",
                            str(Path(tmp) / "run")], check=False,
                                  stdout=subprocess.DEVNULL).returncode
            wall = time.perf_counter() - t0
    return {"n": n, "clock": clock, "duration_s": duration_s, "wall_s": wall, "exit": code}


def one_sweep(seeds: int, levels: int, duration_s: float) -> dict[str, Any]:
    from agents.config import with_duration
    from agents.harness import simulate
    from formation.launch.inprocess import build_links
    from formation.scenario.document import parse_scenario
    from formation.scenario.faults import computer_faults
    from formation.scenario.overrides import apply_overrides, read_toml
    from formation.sweep.spec import plan

    path = ROOT / "scenarios" / "jitter_loss.toml"
    values = ",".join(f"{0.04 * i / max(1, levels - 1):.6g}" for i in range(levels))
    sweep = plan(path, [f"links.0.impairment.jitter.high_s={values}"], seeds, "inprocess",
                 duration_s)
    base = read_toml(path)
    t0 = time.perf_counter()
    for job in sweep.jobs:
        scn = parse_scenario(apply_overrides(base, job.overrides), path)
        cfg = with_duration(scn.to_sim_config(), duration_s)
        simulate(cfg, build_links(scn), computer_faults(scn.faults))
    wall = time.perf_counter() - t0
    return {"jobs": len(sweep.jobs), "duration_s": duration_s, "wall_s": wall,
            "per_job_s": wall / len(sweep.jobs)}


def one_memory(n: int, duration_s: float, streamed: bool) -> dict[str, Any]:
    import inspect

    from agents.harness import simulate

    if streamed and "sink" not in inspect.signature(simulate).parameters:
        return {"n": n, "streamed": True, "peak_rss_mb": None}
    with tempfile.TemporaryDirectory(prefix="bench-mem-") as tmp:
        path = _chain_file(n, Path(tmp))
        wall = _simulate(path, duration_s, _Drop() if streamed else None)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux
    return {"n": n, "streamed": streamed, "duration_s": duration_s, "wall_s": wall,
            "peak_rss_mb": peak}


def _kind(cmdline: list[str]) -> str | None:
    for word, kind in (("car", "car"), ("record", "recorder"), ("router", "router")):
        if word in cmdline[1:6]:
            return kind
    return None


def _descendants(pid: int) -> list[int]:
    parent: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    parent[int(entry)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def _hwm_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def one_rss(scenario: str, duration_s: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-rss-") as tmp:
        proc = subprocess.Popen([sys.executable, "-m", "formation", "run",
                                 str(ROOT / "scenarios" / f"{scenario}.toml"), "--duration",
                                 str(duration_s), "--quiet", "--out", str(Path(tmp) / "run")],
                                stdout=subprocess.DEVNULL)
        peak: dict[str, float] = {}
        while proc.poll() is None:
            pids = [(proc.pid, "launcher")]
            for pid in _descendants(proc.pid):
                try:
                    with open(f"/proc/{pid}/cmdline", "rb") as f:
                        cmd = [a.decode() for a in f.read().split(b"\0") if a]
                except OSError:
                    continue
                kind = _kind(cmd[cmd.index("formation"):] if "formation" in cmd else cmd)
                if kind is not None:
                    pids.append((pid, kind))
            for pid, kind in pids:
                mb = _hwm_mb(pid)
                if mb is not None:
                    peak[kind] = max(peak.get(kind, 0.0), mb)
            time.sleep(0.2)
    return {"scenario": scenario, "duration_s": duration_s, "exit": proc.returncode,
            "peak_rss_mb": peak}


# --------------------------------------------------------------------------------- the driver
def _measure(root: Path, args: list[str]) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(root))
    out = subprocess.run([sys.executable, str(HERE), "_one", *args], cwd=root, env=env,
                         text=True, capture_output=True, check=True)
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def _roots(before: str | None) -> list[tuple[str, Path]]:
    roots = [("this checkout", ROOT)]
    if before is not None:
        sys.path.insert(0, str(ROOT))
        from bench.revisions import checkout

        roots.insert(0, (before, checkout(before)))
    return roots


def _figure(rows: list[tuple[str, dict[str, Any]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    lines: dict[tuple[str, str], list[tuple[int, float]]] = {}
    for rev, r in rows:
        lines.setdefault((rev, r["clock"]), []).append((r["n"], r["wall_s"]))
    for (rev, clock), pts in lines.items():
        xs, ys = zip(*sorted(pts), strict=True)
        ax.plot(xs, ys, marker="o", label=f"{clock}, {rev}")
    duration = rows[0][1]["duration_s"]
    ax.axhline(duration, color="grey", lw=0.8, ls="--", label="real time")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("followers in the chain")
    ax.set_ylabel(f"wall time of a {duration:g} s run [s]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "_one":
        kind, rest = argv[1], argv[2:]
        fn = {"chain": lambda: one_chain(int(rest[0]), float(rest[1]), rest[2]),
              "sweep": lambda: one_sweep(int(rest[0]), int(rest[1]), float(rest[2])),
              "memory": lambda: one_memory(int(rest[0]), float(rest[1]), rest[2] == "1"),
              "rss": lambda: one_rss(rest[0], float(rest[1]))}[kind]
        print(json.dumps(fn()))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("chain", "sweep", "memory", "rss"))
    ap.add_argument("--chains", default=None, help="followers per chain, comma-separated")
    ap.add_argument("--duration", type=float, default=None, help="run length, s")
    ap.add_argument("--clock", default="inprocess,virtual", help="chain: the clocks")
    ap.add_argument("--seeds", type=int, default=100, help="sweep: seeds per jitter level")
    ap.add_argument("--levels", type=int, default=10, help="sweep: jitter levels")
    ap.add_argument("--scenario", default="paper,chain20", help="rss: scenarios")
    ap.add_argument("--before", metavar="REV", help="also measure git revision REV, first")
    ap.add_argument("--figure", type=Path, default=None, help="chain: write the figure here")
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs", flush=True)
    roots = _roots(args.before)
    rows: list[tuple[str, dict[str, Any]]] = []
    if args.what == "chain":
        dur = args.duration or 40.0
        for clock in args.clock.split(","):
            for n in map(int, (args.chains or "1,5,20,50,100,200").split(",")):
                for rev, root in roots:
                    r = _measure(root, ["chain", str(n), str(dur), clock])
                    rows.append((rev, r))
                    print(f"{clock:9s} {n:4d} followers, {dur:g} s: wall {r['wall_s']:8.2f} s "
                          f"({dur / r['wall_s']:.2f}x real time), exit {r['exit']}  [{rev}]",
                          flush=True)
        if args.figure is not None:
            _figure(rows, args.figure)
    elif args.what == "sweep":
        dur = args.duration or 10.0
        for rev, root in roots:
            r = _measure(root, ["sweep", str(args.seeds), str(args.levels), str(dur)])
            print(f"{r['jobs']} jobs of {dur:g} s in one process: wall {r['wall_s']:.1f} s, "
                  f"{r['per_job_s']:.3f} s per job  [{rev}]", flush=True)
    elif args.what == "memory":
        dur = args.duration or 40.0
        for n in map(int, (args.chains or "20,100").split(",")):
            for rev, root in roots:
                for streamed in (False, True):
                    r = _measure(root, ["memory", str(n), str(dur), "1" if streamed else "0"])
                    how = "streamed to a sink" if streamed else "tables kept"
                    if r["peak_rss_mb"] is None:
                        print(f"{n:4d} followers, {how}: no sink in this revision  [{rev}]")
                        continue
                    print(f"{n:4d} followers, {dur:g} s, {how}: peak RSS "
                          f"{r['peak_rss_mb']:.0f} MB, wall {r['wall_s']:.1f} s  [{rev}]",
                          flush=True)
    else:
        dur = args.duration or 10.0
        for scenario in args.scenario.split(","):
            for rev, root in roots:
                r = _measure(root, ["rss", scenario, str(dur)])
                kinds = ", ".join(f"{k} {v:.0f} MB" for k, v in sorted(r["peak_rss_mb"].items()))
                print(f"{scenario}, {dur:g} s real time, exit {r['exit']}: peak RSS {kinds}  "
                      f"[{rev}]", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
