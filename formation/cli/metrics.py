"""``formation metrics schema | check``: the model of ``metrics.json`` from the command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from formation.analysis.metrics_file import MetricsFileError, load_metrics
from formation.analysis.metrics_model import SCHEMA_VERSION, metrics_schema_text
from formation.exit_codes import ExitCode


def cli_schema(args: argparse.Namespace) -> int:
    """``formation metrics schema [-o FILE]``: the JSON Schema of ``metrics.json``
    (``docs/metrics.schema.json`` is this output)."""
    text = metrics_schema_text()
    if args.output in (None, "-"):
        sys.stdout.write(text)
        return ExitCode.OK
    try:
        Path(args.output).write_text(text, encoding="utf-8")
    except OSError as exc:
        print(f"formation metrics schema: {exc}", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK


def cli_check(args: argparse.Namespace) -> int:
    """``formation metrics check RUN...``: ``OK RUN`` when its metrics.json fits the model,
    else the problem (the file and the field); 0 when all fit, 2 otherwise."""
    failed = 0
    for run in args.runs:
        try:
            load_metrics(run)
        except (MetricsFileError, FileNotFoundError) as exc:
            failed += 1
            print(f"FAIL {exc}")
            continue
        print(f"OK   {run} (schema_version {SCHEMA_VERSION})")
    return ExitCode.INVALID if failed else ExitCode.OK
