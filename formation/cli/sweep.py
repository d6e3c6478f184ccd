"""The ``formation sweep`` command line (kept apart from ``formation/sweep/runner.py`` so that
building the parser imports nothing heavy). See ``formation/sweep/runner.py`` for what a sweep
is and writes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from formation.cli.settings import with_settings
from formation.exit_codes import ExitCode
from formation.scenario.document import ScenarioError
from formation.scenario.overrides import OverrideError
from formation.settings import Settings
from formation.sweep import SCHEDULER_TIMEOUT_S


@with_settings
def cli_sweep(args: argparse.Namespace, settings: Settings) -> int:
    """``formation sweep``: exit 0 if every job finished, 1 if some failed or the ``--scheduler``
    was lost part way (the finished jobs are kept), 2 on bad input (an unreachable
    ``--scheduler`` included: nothing is written then)."""
    # here, not at the top: every process's command line builds this parser (pyarrow,
    # matplotlib)
    from formation.sweep.jobs import ClusterLost
    from formation.sweep.plots import plot_sweep
    from formation.sweep.runner import run_sweep
    from formation.sweep.spec import plan

    if args.plot is not None:

        try:
            figs = plot_sweep(Path(args.plot))
        except (OSError, ValueError) as exc:
            print(f"formation sweep --plot: {exc}", file=sys.stderr)
            return ExitCode.INVALID
        print(f"wrote {len(figs)} figure(s) in {Path(args.plot) / 'figures'}")
        return ExitCode.OK
    if args.scenario is None or args.out is None:
        print("formation sweep: SCENARIO and --out DIR are required (or --plot DIR)",
              file=sys.stderr)
        return ExitCode.INVALID
    clock = "inprocess" if args.inprocess else (args.clock or "real")
    if args.inprocess and args.clock not in (None, "inprocess"):
        print("formation sweep: --inprocess and --clock exclude each other", file=sys.stderr)
        return ExitCode.INVALID
    try:
        sweep = plan(args.scenario, args.set or [], args.seeds, clock, args.duration)
        if args.jobs is not None and args.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
        if args.scheduler is not None and args.jobs is not None:
            raise ValueError("--jobs sets how many jobs run at a time on this machine; with "
                             "--scheduler the workers' threads decide: give one of them")
        if not args.scheduler_timeout > 0:
            raise ValueError(f"--scheduler-timeout must be > 0 s, got {args.scheduler_timeout}")
    except (ScenarioError, OverrideError, ValueError) as exc:
        print(f"formation sweep: {exc}" if not isinstance(exc, ScenarioError) else str(exc),
              file=sys.stderr)
        return ExitCode.INVALID
    try:
        summary = run_sweep(sweep, args.out, args.jobs or 1, bool(args.quiet),
                            scheduler=args.scheduler,
                            scheduler_timeout_s=args.scheduler_timeout, settings=settings)
    except ValueError as exc:
        print(f"formation sweep: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    except ClusterLost as exc:
        print(f"formation sweep: {exc}", file=sys.stderr)
        return ExitCode.FAILED
    except KeyboardInterrupt:
        print("formation sweep: interrupted (finished jobs are kept; run again to resume)",
              file=sys.stderr)
        return ExitCode.INTERRUPTED
    out = Path(args.out)
    print(f"results: {out / 'results.parquet'} ({summary['jobs']} job(s), "
          f"{summary['ran']} run now); figures: {len(summary['figures'])} in {out / 'figures'}")
    if summary["failed"]:
        print(f"failed jobs: {', '.join(summary['failed'])} (see {out / 'logs'})",
              file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK


def add_parser(sub: Any, common: argparse.ArgumentParser, handler: Any) -> None:
    """The ``sweep`` subcommand's options (hooked into ``formation/cli/app.py``)."""
    p = sub.add_parser("sweep", parents=[common], help="sweep scenario parameters over seeds",
                       description="Run a scenario over the cartesian product of --set values "
                                   "times seeds; write one results table and figures.")
    p.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO", help="scenario file")
    p.add_argument("--set", metavar="PATH=V1,V2", action="append",
                   help="a dotted path into the scenario file and its values (repeatable), "
                        "e.g. links.0.impairment.loss.p=0,0.05 or cars.F1.delay_s=0.3,0.5")
    p.add_argument("--seeds", metavar="N", type=int, default=1,
                   help="repetitions per point: scenario.seed = file's seed + 0..N-1")
    p.add_argument("--jobs", metavar="J", type=int, default=None,
                   help="jobs at a time on this machine (one-process and virtual-clock runs "
                        "only; default 1)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run the jobs on the dask.distributed cluster of this scheduler, e.g. "
                        "tcp://10.0.0.1:8786 (one-process and virtual-clock runs; the run "
                        "directories come back here; needs the `cluster` extra)")
    p.add_argument("--scheduler-timeout", metavar="S", type=float, default=SCHEDULER_TIMEOUT_S,
                   help=f"seconds to reach the scheduler (default {SCHEDULER_TIMEOUT_S:g})")
    p.add_argument("--inprocess", action="store_true", help="one-process runs (simulated time)")
    p.add_argument("--clock", choices=("virtual", "real"), default=None,
                   help="distributed runs on the virtual or the real clock (default real)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="override [scenario] duration_s (s)")
    p.add_argument("--out", metavar="DIR", default=None, help="the sweep directory")
    p.add_argument("--plot", metavar="DIR", default=None,
                   help="only redraw the figures of an existing sweep directory")
    p.add_argument("--quiet", action="store_true", help="print only the result and errors")
    p.set_defaults(handler=handler)
