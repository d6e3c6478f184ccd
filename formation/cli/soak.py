"""``formation soak [SCENARIO] --minutes M [--every S] [--out DIR]``: a long real-time run,
sampled per process (`formation.launch.soak`, imported when the command runs, so that building
the parser imports nothing heavy)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from formation.exit_codes import ExitCode


def add_parser(sub: Any, common: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``soak`` subcommand's options."""
    p = sub.add_parser("soak", parents=[common], help="a long real-time run, sampled per process",
                       description="Run a scenario in real time (formation run) for M minutes "
                                   "and sample every process (memory, descriptors, threads), "
                                   "the run directory's size, pose latency, late ticks, lost "
                                   "samples and missing chunks into RUN/soak/samples.csv, "
                                   "plotted to RUN/soak/soak.png. Says the disk it may need "
                                   "first and refuses (exit 2) when it is not free.")
    p.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO",
                   help="scenario file (default: the shipped scenarios/paper.toml)")
    p.add_argument("--minutes", metavar="M", type=float, required=True,
                   help="the run's length, min (it overrides [scenario] duration_s)")
    p.add_argument("--every", metavar="S", type=float, default=None,
                   help="sampling period, s (default: formation.launch.soak.DEFAULT_EVERY_S)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="run directory (default: runs/<scenario>-<YYYYmmdd-HHMMSS>)")
    return p


def cli_soak(args: argparse.Namespace) -> int:
    """``formation soak``: the run's exit code; 2 for bad input or too little disk."""
    from formation.launch.soak import DEFAULT_EVERY_S, Soak
    from formation.rundir.directory import default_run_path
    from formation.scenario.document import ScenarioError, load_scenario, packaged_scenario

    every = DEFAULT_EVERY_S if args.every is None else args.every
    path = Path(args.scenario) if args.scenario else packaged_scenario("paper")
    try:
        scenario = load_scenario(path)
    except ScenarioError as exc:
        print(exc, file=sys.stderr)
        return ExitCode.INVALID
    out = Path(args.out) if args.out else default_run_path(scenario.name)
    try:
        soak = Soak(scenario, path, out, args.minutes, every)
    except ValueError as exc:
        print(f"formation soak: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    print(f"soak: {scenario.name} for {args.minutes:g} min, a sample every {every:g} s; "
          f"the run directory may need up to {soak.need / 1e9:.2f} GB", flush=True)
    refusal = soak.check_disk()
    if refusal is not None:
        print(f"formation soak: refused: {refusal}", file=sys.stderr)
        return ExitCode.INVALID
    return soak.run().exit_code
