"""``formation run``: a scenario as separate processes, or in one process (``--inprocess``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from formation.analysis.metrics_file import load_metrics
from formation.analysis.recoveries import check_recovery
from formation.analysis.summary import summary_table
from formation.cli.ros2 import ros2_options, ros2_problems
from formation.cli.settings import with_settings
from formation.exit_codes import ExitCode
from formation.launch.inprocess import run_inprocess
from formation.launch.launcher import Launcher
from formation.rundir.directory import default_run_path
from formation.scenario.budget import duration_problem
from formation.scenario.document import ScenarioError, load_scenario, packaged_scenario
from formation.settings import Settings


@with_settings
def cli_run(args: argparse.Namespace, settings: Settings) -> int:
    """``formation run [SCENARIO]``: the product's main job."""
    path = Path(args.scenario) if args.scenario else packaged_scenario("paper")
    try:
        scenario = load_scenario(path)
    except ScenarioError as exc:
        print(exc, file=sys.stderr)
        return ExitCode.INVALID
    if args.duration is not None and (why := duration_problem(
            len(scenario.cars), args.duration, scenario.scenario.control_rate_hz, "--duration")):
        print(f"formation run: {why}", file=sys.stderr)
        return ExitCode.INVALID
    out = Path(args.out) if args.out else default_run_path(scenario.name)
    try:
        live_port = live_option(args)
        ros2 = ros2_options(scenario, args)
        problems = ros2_problems(scenario, ros2, getattr(args, "clock", None)
                                 or scenario.scenario.clock, bool(args.inprocess),
                                 bool(getattr(args, "secure", False)))
        if problems:
            raise ValueError("\n".join(problems))
    except ValueError as exc:
        print(f"formation run: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    if args.inprocess:
        run_dir = run_inprocess(scenario, out, duration_s=args.duration)
        metrics = load_metrics(run_dir)
        print(summary_table(metrics))
        print(f"run directory: {run_dir}")
        return check_recovery(metrics.recovery, lambda text: print(f"formation run: {text}",
                                                                   file=sys.stderr))
    launcher = Launcher(
        scenario, path, out, settings, args.duration, bool(args.quiet),
        clock_mode=getattr(args, "clock", None),
        strict_realtime=bool(getattr(args, "strict_realtime", False)), live_port=live_port,
        ros2=ros2,
    )
    if getattr(args, "secure", False):
        launcher.secure_pki = Path(args.pki) if args.pki else out / "pki"
    elif getattr(args, "pki", None):
        print("formation run: --pki needs --secure", file=sys.stderr)
        return ExitCode.INVALID
    try:
        return launcher.run()
    except KeyboardInterrupt:  # a further Ctrl-C after the children were reaped (summary)
        return ExitCode.INTERRUPTED


def live_option(args: Any) -> int | None:
    """``formation run --live [PORT]``: the port the recorder serves the run on (None: no live
    view), said on stdout unless ``--quiet``; ValueError naming the flag when it cannot be."""
    port = getattr(args, "live", None)
    if port is None:
        return None
    if getattr(args, "inprocess", False):
        raise ValueError("--live needs a distributed run (real or virtual clock), not --inprocess")
    if not 0 <= int(port) <= 65535:
        raise ValueError(f"--live port must be in 0..65535, got {port}")
    if not getattr(args, "quiet", False):
        where = f"ws://127.0.0.1:{port}" if port else "a free port (see RUN/log/live.json)"
        print(f"live view on {where}: in Foxglove, Open connection -> Foxglove WebSocket")
    return int(port)
