"""The ``formation echo`` command line (apart from ``formation/process/echo.py``, so that building
the parser imports no Zenoh). See ``formation/process/echo.py``."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(sub: Any, common: argparse.ArgumentParser, handler: Any) -> None:
    """The ``echo`` subcommand's options (hooked into ``formation/cli/app.py``)."""
    p = sub.add_parser("echo", parents=[common], help="print live bus traffic, decoded",
                       description="Subscribe to KEYEXPR and print every sample decoded, one "
                                   "line each (Ctrl-C ends).")
    p.add_argument("keyexpr", metavar="KEYEXPR",
                   help="Zenoh key expression, e.g. 'formation/**' or, with --run, 'car/*/pose'")
    p.add_argument("--run", metavar="ID|RUN_DIR", default=None,
                   help="a run id, or a run directory (its log/bus.json names id and router)")
    p.add_argument("--connect", metavar="EP", nargs="+", action="extend", default=None,
                   help="Zenoh endpoint(s) to connect to (default: --run's router, the "
                        "FORMATION_ZENOH_* environment)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--count", metavar="N", type=int, default=None,
                   help="stop after N samples (or --timeout s without one)")
    p.add_argument("--timeout", metavar="S", type=float, default=10.0,
                   help="with --count: give up after S s without a sample (default 10)")
    p.set_defaults(handler=handler)
