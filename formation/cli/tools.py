"""The tools around runs: ``plot``, ``export``, ``convert``, ``analyze``, ``compose``, ``pki``
and ``echo``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import zenoh

from agents.string_stability import analyze, format_table
from bus.config import BusSettings
from bus.session import open_session, undeclare_quietly
from formation.analysis.plots import plot_run
from formation.analysis.string_stability import analysis_dict, plot_magnitude
from formation.cli.settings import with_settings
from formation.deploy.compose import compose_for
from formation.exit_codes import ExitCode
from formation.process.echo import CONNECT_TIMEOUT_MS as ECHO_CONNECT_TIMEOUT_MS
from formation.process.echo import decode_sample, plain_value, recv_within, resolve_target
from formation.rundir.convert import convert_run
from formation.rundir.directory import RunDirectory
from formation.rundir.export import export_csv
from formation.rundir.meta import write_meta
from formation.scenario.document import ScenarioError, load_scenario
from formation.secure import pki as pkimod
from formation.settings import Settings


def cli_plot(args: Any) -> int:
    """``formation plot RUN``: write the figures of ``args.run``; 0 on success, 2 on error."""
    try:
        paths = plot_run(args.run)
    except ValueError as exc:
        print(f"formation plot: error: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    for p in paths:
        print(p)
    return ExitCode.OK


def cli_export(args: argparse.Namespace) -> int:
    """``formation export RUN [--csv] [--out DIR]``; exit 2 on a bad RUN."""
    if getattr(args, "parquet", False):
        print("formation export: --parquet is gone: the run directory's tables are plain "
              "Parquet already; `formation convert RUN` rewrites those of an older version",
              file=sys.stderr)
        return ExitCode.INVALID
    try:
        files = export_csv(args.run, args.out)
    except ValueError as exc:
        print(f"formation export: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    print(f"wrote {len(files)} CSV table(s) under "
          f"{Path(args.out) if args.out else Path(args.run) / 'csv'}")
    return ExitCode.OK


def cli_convert(args: argparse.Namespace) -> int:
    """``formation convert RUN...``: today's table form and ``meta.json``; exit 2 on a bad RUN
    (the runs before it are converted, the others untouched)."""
    for run in args.runs:
        try:
            files = convert_run(run)
            write_meta(RunDirectory.open(run))
        except (ValueError, OSError) as exc:
            print(f"formation convert: {exc}", file=sys.stderr)
            return ExitCode.INVALID
        print(f"{run}: {len(files)} table(s) rewritten, meta.json written")
    return ExitCode.OK


def cli_analyze(args: argparse.Namespace) -> int:
    """Print the table and the verdict, write the plot (and the JSON when asked)."""

    try:
        scn = load_scenario(args.scenario)
        sim = scn.to_sim_config()
    except (ScenarioError, ValueError) as exc:
        print(str(exc), file=sys.stderr)
        return ExitCode.INVALID
    result = analyze(sim)
    print(f"{scn.name}: linearised sampled-data transfer predecessor path -> follower path, "
          f"{sim.timing.control_rate_hz:g} Hz control, {sim.timing.publish_rate_hz:g} Hz poses")
    for line in format_table(result):
        print(line)
    plot = Path(args.plot) if args.plot else Path(f"{scn.name}-string-stability.png")
    try:
        plot_magnitude(result, plot, f"{scn.name}: |H| predecessor path -> follower path")
        print(f"magnitude plot: {plot}")
        if args.json:
            Path(args.json).write_text(json.dumps(analysis_dict(result), indent=2) + "\n",
                                       encoding="utf-8")
    except OSError as exc:
        print(f"formation analyze: {exc}", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK


def cli_compose(args: argparse.Namespace) -> int:
    """Entry of ``formation compose SCENARIO [-o FILE]``: write the YAML to FILE or stdout."""
    try:
        text = compose_for(args.scenario, secure=bool(getattr(args, "secure", False)))
    except (OSError, ValueError) as exc:
        print(f"formation compose: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    output = getattr(args, "output", None)
    if output in (None, "-"):
        sys.stdout.write(text)
    else:
        Path(output).write_text(text, encoding="utf-8")
    return ExitCode.OK


def cli_pki(args: argparse.Namespace) -> int:
    """``formation pki init DIR --scenario FILE [--san NAME ...] [--days N]``."""

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(exc, file=sys.stderr)
        return ExitCode.INVALID
    try:
        made = pkimod.init_pki(args.dir, scenario.car_ids, sans=args.san or [],
                               days=int(args.days))
    except (ValueError, OSError) as exc:
        print(f"formation pki init: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    print(f"{args.dir}: CA and {len(made)} identities: {', '.join(i.name for i in made)}")
    return ExitCode.OK


@with_settings
def cli_echo(args: argparse.Namespace, env: Settings) -> int:
    """``formation echo``: exit 0 on Ctrl-C or after ``--count`` samples, 2 on bad input."""
    try:
        key, connect = resolve_target(args)
        settings = env.bus_settings()
        if connect:
            settings = settings.with_connect(connect).model_copy(
                update={"mode": "client", "connect_timeout_ms": ECHO_CONNECT_TIMEOUT_MS})
            settings = BusSettings.model_validate(settings.model_dump())
    except (ValueError, KeyError, OSError, zenoh.ZError) as exc:
        print(f"formation echo: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    n = 0
    limit = args.count
    out = sys.stdout
    where = ", ".join(settings.connect) or "this host's peers"
    try:
        session_cm = open_session(settings)
        session = session_cm.__enter__()
    except zenoh.ZError as exc:
        print(f"formation echo: no router answers at {where} within "
              f"{ECHO_CONNECT_TIMEOUT_MS / 1000:g} s (has the run ended?): {exc}",
              file=sys.stderr)
        return ExitCode.FAILED
    print(f"formation echo: {key} via {where} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(4096))
    try:
        while limit is None or n < limit:
            sample = sub.recv() if limit is None else recv_within(sub, args.timeout)
            if sample is None:
                break
            k = str(sample.key_expr)
            e = str(sample.encoding)
            schema, value = decode_sample(k, e, sample.payload.to_bytes())
            if args.json:
                out.write(json.dumps({"key": k, "encoding": e, "schema": schema,
                                      "value": plain_value(value)}) + "\n")
            else:
                out.write(f"{k} {schema} {json.dumps(plain_value(value))}\n")
            out.flush()
            n += 1
    except KeyboardInterrupt:
        pass
    finally:
        undeclare_quietly(sub)
        session_cm.__exit__(None, None, None)
    return ExitCode.OK
