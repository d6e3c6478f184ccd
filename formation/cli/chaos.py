"""``formation chaos SCENARIO --seed S --minutes M [--clock C | --inprocess] [--out DIR]``: a
randomised fault campaign and a verdict per invariant (`formation.launch.chaos`, imported when
the command runs, so that building the parser imports nothing heavy)."""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path
from typing import Any

from formation.exit_codes import ExitCode


def add_parser(sub: Any, common: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``chaos`` subcommand's options."""
    p = sub.add_parser("chaos", parents=[common], help="a randomised fault campaign, checked",
                       description="Draw a fault schedule from a seed ([chaos] of the scenario, "
                                   "its defaults without one), write it to RUN/faults.csv and "
                                   "RUN/chaos/schedule.csv, run it, then print a verdict per "
                                   "invariant: no reversal, recovery, no divergence, nothing "
                                   "lost, clean end.")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario file")
    p.add_argument("--seed", metavar="S", type=int, default=None,
                   help="seed of the draw (default: [chaos] seed)")
    p.add_argument("--minutes", metavar="M", type=float, required=True,
                   help="the run's length, min (it overrides [scenario] duration_s)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--clock", choices=("real", "virtual"), default="real",
                   help="distributed run clock (default real; virtual: partitions only)")
    g.add_argument("--inprocess", action="store_true",
                   help="every car in this process (simulated time)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="run directory (default: runs/<scenario>-<YYYYmmdd-HHMMSS>)")
    p.add_argument("--quiet", action="store_true", help="no progress lines from the run")
    return p


def cli_chaos(args: argparse.Namespace) -> int:
    """``formation chaos``: 0 when every invariant holds; 2 for bad input."""
    from formation.launch.chaos import Campaign
    from formation.rundir.directory import default_run_path
    from formation.scenario.document import ScenarioError

    clock = "inprocess" if args.inprocess else args.clock
    path = Path(args.scenario)
    try:
        campaign = Campaign(path, Path("."), args.seed, args.minutes, clock)
    except ScenarioError as exc:
        print(exc, file=sys.stderr)
        return ExitCode.INVALID
    except ValueError as exc:
        print(f"formation chaos: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    campaign.out = Path(args.out) if args.out else default_run_path(
        f"{campaign.scenario.name}-chaos")
    drawn = Counter(f.kind for f in campaign.faults)
    kinds = ", ".join(f"{n} {k}" for k, n in sorted(drawn.items())) or "none"
    seed = campaign.scenario.chaos.seed if campaign.scenario.chaos is not None else None
    print(f"chaos: {campaign.scenario.name}, seed {seed}, {args.minutes:g} min, {clock}: "
          f"{len(campaign.faults)} faults ({kinds})", flush=True)
    result = campaign.run(quiet=bool(args.quiet))
    for v in result.verdicts:
        print(v.line())
    print(f"run directory: {result.path}")
    return result.exit_code
