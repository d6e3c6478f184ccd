"""`formation`: the command-line entry point (``[project.scripts] formation = formation.cli:main``).

Only this module parses the command line (`build_parser`: every subcommand and its options;
``formation --help`` lists them, and the exit codes of `formation.exit_codes`). Each subcommand
is dispatched lazily (imported when used) to ``cli_<name>(args)`` of a module in this package
(`DISPATCH`), which takes the argparse Namespace and returns the exit code, so a module that is
missing or broken gives a one-line error instead of a traceback, and ``formation --help`` stays
fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

from formation.cli.chaos import add_parser as add_chaos_parser
from formation.cli.echo import add_parser as add_echo_parser
from formation.cli.ros2 import add_parser as add_robot_parser
from formation.cli.soak import add_parser as add_soak_parser
from formation.cli.sweep import add_parser as add_sweep_parser
from formation.exit_codes import ExitCode
from formation.exit_codes import describe as describe_exit_codes
from formation.scenario.document import DEFAULT_SCENARIO
from formation.version import VERSION as __version__

log = logging.getLogger("formation.cli.app")


LOG_LEVELS = ("debug", "info", "warning", "error", "critical")

#: subcommand -> the module it is dispatched to (function ``cli_<last word>``, `_handler_of`).
DISPATCH: dict[str, str] = {
    "run": "formation.cli.run", "car": "formation.cli.processes",
    "record": "formation.cli.processes", "router": "formation.cli.processes",
    "plot": "formation.cli.tools", "export": "formation.cli.tools",
    "convert": "formation.cli.tools",
    "echo": "formation.cli.tools", "compose": "formation.cli.tools",
    "pki": "formation.cli.tools", "analyze": "formation.cli.tools",
    "scenario check": "formation.cli.scenario", "scenario schema": "formation.cli.scenario",
    "scenario resolve": "formation.cli.scenario", "scenario chain": "formation.cli.scenario",
    "metrics schema": "formation.cli.metrics", "metrics check": "formation.cli.metrics",
    "sweep": "formation.cli.sweep", "settings": "formation.cli.settings",
    "robot": "formation.cli.ros2",
    "soak": "formation.cli.soak",
    "chaos": "formation.cli.chaos",
}


def _handler_of(command: str) -> tuple[str, str]:
    """(module, function) of a subcommand: ``formation scenario chain`` -> ``cli_chain``."""
    return DISPATCH[command], "cli_" + command.split()[-1]


def _default_scenario() -> str:
    return str(DEFAULT_SCENARIO)










# --------------------------------------------------------------------------- lazy dispatch
def _dispatch(command: str) -> Callable[[argparse.Namespace], int]:
    module_name, func_name = _handler_of(command)

    def handler(args: argparse.Namespace) -> int:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                print(f"formation {command}: not available in this installation "
                      f"(module {module_name} does not exist yet)", file=sys.stderr)
            else:
                print(f"formation {command}: cannot import {module_name}: {exc}",
                      file=sys.stderr)
            return ExitCode.FAILED
        except ImportError as exc:
            print(f"formation {command}: cannot import {module_name}: {exc}", file=sys.stderr)
            return ExitCode.FAILED
        func = getattr(module, func_name, None)
        if not callable(func):
            print(f"formation {command}: {module_name} has no {func_name}(args)",
                  file=sys.stderr)
            return ExitCode.FAILED
        rc = func(args)
        return int(rc) if rc is not None else ExitCode.OK

    handler.__name__ = f"dispatch_{command}"
    return handler


# --------------------------------------------------------------------------- the parser
def _connect_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", metavar="EP", nargs="+", action="extend", default=None,
                   help="Zenoh endpoint(s) to connect to, e.g. tcp/127.0.0.1:7447 "
                        "(repeatable; default: the scenario's [bus] and FORMATION_ZENOH_*)")
    p.add_argument("--mode", choices=("peer", "client"), default=None,
                   help="Zenoh session mode (default: [bus] mode, FORMATION_ZENOH_MODE; a remote "
                        "--connect without either makes a client). Flags win over both")
    _pki_arg(p)


def _pki_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pki", metavar="DIR", default=None,
                   help="secure profile: present DIR/<identity>.crt, trust DIR/ca.crt only, "
                        "tls/ endpoints (also FORMATION_PKI; see formation pki init)")


def _run_process_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="override [scenario] duration_s (s; also FORMATION_DURATION_S)")
    p.add_argument("--supervised", action="store_true",
                   help="stop when the launcher's liveliness token disappears")
    _clock_arg(p)


def _ros2_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ros2", action="store_true",
                   help="publish the ROS 2 view: each car's pose, odometry and /tf, the "
                        "leader's path, through rmw_zenoh (also [ros2] enabled; docs/ros2.md)")
    p.add_argument("--ros-domain", metavar="N", type=int, default=None,
                   help="ROS_DOMAIN_ID of the view and the ROS 2 bodies (default [ros2] "
                        "domain_id, 0)")
    p.add_argument("--ros-namespace", metavar="NS", default=None,
                   help="namespace of the view's topics (default [ros2] namespace, "
                        "'formation'; '' for none)")


def _live_arg(p: argparse.ArgumentParser, help_: str, const: int | None) -> None:
    """``--live [PORT]`` (``const``: the port when none is given; None: PORT required)."""
    p.add_argument("--live", metavar="PORT", nargs=None if const is None else "?", type=int,
                   const=const, default=None, help=help_)


def _clock_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clock", choices=("real", "virtual"), default=None,
                   help="run clock: real time, or virtual (simulated time, deterministic, "
                        "equal to --inprocess); default: [scenario] clock, else real")


def _process_parser(
    sub: Any, common: argparse.ArgumentParser, name: str, description: str,
    own: tuple[str, str, str], run_id_required: bool, wait: tuple[str, str, str],
) -> argparse.ArgumentParser:
    """A subcommand that runs one process of a distributed run (``car``, ``record``).

    ``own``: its required flag (flag, metavar, help); ``wait``: its start-up wait flag (flag,
    what it waits for, default), seconds.
    """
    p = sub.add_parser(name, parents=[common], help=description[0].lower() + description[1:-1],
                       description=description)
    p.add_argument("--scenario", metavar="FILE", required=True, help="scenario file")
    flag, metavar, help_ = own
    p.add_argument(flag, metavar=metavar, required=True, help=help_)
    p.add_argument("--run-id", metavar="ID", required=run_id_required, default=None,
                   help="run id (the bus key prefix)")
    flag, what, default = wait
    p.add_argument(flag, metavar="S", type=float, default=None,
                   help=f"how long to wait for {what} (s; default {default})")
    _connect_arg(p)
    _run_process_args(p)
    p.set_defaults(handler=_dispatch(name))
    return p


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `formation` (every subcommand and its options)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--log-level", choices=LOG_LEVELS, default=argparse.SUPPRESS,
                        help="logging level (default: warning)")

    parser = argparse.ArgumentParser(
        prog="formation",
        description="Distributed leader-follower formation control of non-holonomic cars "
                    "(GPI observers), one OS process per car on Eclipse Zenoh.",
        epilog="exit codes:\n" + describe_exit_codes(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[common],
    )
    parser.add_argument("--version", action="version", version=f"formation {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("run", parents=[common], help="run a scenario, write a run directory",
                       description="Run a scenario (one process per car on Zenoh, or "
                                   "--inprocess) and write its run directory.")
    p.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO",
                   help="scenario file (default: the shipped scenarios/paper.toml)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="run directory (default: runs/<scenario>-<YYYYmmdd-HHMMSS>)")
    _live_arg(p, "serve the run live to Foxglove on ws://127.0.0.1:PORT (default 8765; 0: any "
                 "free port, written to RUN/log/live.json)", const=8765)
    p.add_argument("--inprocess", action="store_true",
                   help="simulate every car in this process (the harness; simulated time)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="override [scenario] duration_s (s)")
    p.add_argument("--quiet", action="store_true", help="print only errors")
    p.add_argument("--secure", action="store_true",
                   help="secure profile: an mTLS router with access control, every process a "
                        "client with its own certificate (a fresh PKI in <run>/pki/)")
    p.add_argument("--pki", metavar="DIR", default=None,
                   help="with --secure: use this PKI instead of a fresh one")
    _clock_arg(p)
    p.add_argument("--strict-realtime", action="store_true",
                   help="exit with 3 when a car did not hold real time (metrics.json: realtime)")
    _ros2_args(p)
    p.set_defaults(handler=_dispatch("run"))

    p = _process_parser(sub, common, "car", "Run one car of a scenario as its own process.",
                    ("--car", "ID", "the car's id in [[cars]]"), run_id_required=False,
                    wait=("--epoch-wait-s", "the run's epoch",
                          "formation.process.car.EPOCH_WAIT_S"))
    p.add_argument("--state-file", metavar="PATH", default=None,
                   help="write the car's true state every tick (for a restart fault)")
    p.add_argument("--restart", metavar="N", type=int, default=0,
                   help="restart N of the car: start where --state-file says "
                   "(formation/process/restart.py)")
    p.add_argument("--epoch", metavar="UNIX_S", type=float, default=None,
                   help="the run's epoch, for a restart (no start message is waited for)")
    _ros2_args(p)
    p = _process_parser(sub, common, "record", "Record every car's telemetry of a run into a "
                        "run directory.", ("--out", "DIR", "run directory to write"),
                        run_id_required=True,
                        wait=("--alive-timeout-s", "every car to be alive and waiting",
                              "formation.process.recorder.ALIVE_TIMEOUT_S"))
    _live_arg(p, "serve the run live to Foxglove on ws://127.0.0.1:PORT (0: any free port, "
                 "written to RUN/log/live.json)", const=None)

    p = sub.add_parser("plot", parents=[common], help="draw the figures of a run directory",
                       description="Write figures/*.png of a run directory.")
    p.add_argument("run", metavar="RUN", help="run directory")
    p.set_defaults(handler=_dispatch("plot"))

    p = sub.add_parser("export", parents=[common], help="CSV copies of a run directory's tables",
                       description="Write CSV copies of a run directory's Parquet tables.")
    p.add_argument("run", metavar="RUN", help="run directory")
    p.add_argument("--csv", action="store_true", help="write CSV (the only format; the default)")
    p.add_argument("--parquet", action="store_true", help=argparse.SUPPRESS)  # gone: a clear error
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output directory (default RUN/csv)")
    p.set_defaults(handler=_dispatch("export"))

    p = sub.add_parser("convert", parents=[common],
                       help="rewrite an older run directory's tables as plain Parquet",
                       description="Rewrite the tables of run directories written by an older "
                                   "version (the compact codec) as plain Parquet with their "
                                   "declared dtypes, in place, each checked bit for bit before "
                                   "it replaces the old file; write meta.json.")
    p.add_argument("runs", metavar="RUN", nargs="+", help="run directory")
    p.set_defaults(handler=_dispatch("convert"))

    add_echo_parser(sub, common, _dispatch("echo"))

    add_sweep_parser(sub, common, _dispatch("sweep"))

    add_robot_parser(sub, common, _dispatch("robot"))

    p = sub.add_parser("compose", parents=[common], help="docker-compose file for a scenario",
                       description="Write a docker-compose file that runs a scenario's cars "
                                   "as containers.")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario file (in scenarios/)")
    p.add_argument("-o", "--output", metavar="FILE", default=None,
                   help="output file (default: stdout)")
    p.add_argument("--secure", action="store_true",
                   help="the secure variant: mTLS router with access control, certificates "
                        "from ./pki mounted as secrets")
    p.set_defaults(handler=_dispatch("compose"))

    p = sub.add_parser("router", parents=[common], help="host a Zenoh router in this process",
                       description="Host a Zenoh router (the local stand-in for zenohd).")
    p.add_argument("--listen", metavar="EP", action="append", required=True,
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    _pki_arg(p)
    p.add_argument("--scenario", metavar="FILE", default=None,
                   help="with --pki: the scenario whose cars the access control admits")
    p.add_argument("--no-log-denials", dest="log_denials", action="store_false",
                   help="with --pki: do not read Zenoh's access-control trace log to count and "
                        "log refused messages (it costs latency: bench/bench_tls.py)")
    p.set_defaults(handler=_dispatch("router"))

    p = sub.add_parser("pki", parents=[common], help="certificates of the secure profile",
                       description="Create the secure profile's certificates.")
    psub = p.add_subparsers(dest="pki_command", metavar="ACTION", required=True)
    q = psub.add_parser("init", parents=[common], help="a CA and one certificate per process",
                        description="Create DIR/ca.crt and DIR/<name>.crt, DIR/<name>.key for "
                                    "every car, the recorder, the launcher and the router.")
    q.add_argument("dir", metavar="DIR", help="directory to create (must not hold a PKI)")
    q.add_argument("--scenario", metavar="FILE", required=True, help="scenario file (its cars)")
    q.add_argument("--san", metavar="NAME", action="append", default=[],
                   help="an IP address or DNS name clients use to reach the router (repeatable;"
                        " 127.0.0.1 and localhost are always included)")
    q.add_argument("--days", metavar="N", type=int, default=90, help="validity (days)")
    q.set_defaults(handler=_dispatch("pki"))

    p = sub.add_parser("settings", parents=[common], help="the FORMATION_* runtime settings",
                       description="Print every FORMATION_* setting and the value this "
                                   "environment gives it (exit 2 when one is invalid), or the "
                                   "reference docs/settings.md.")
    p.add_argument("--markdown", action="store_true",
                   help="print the reference docs/settings.md, generated from the settings model")
    p.set_defaults(handler=_dispatch("settings"))

    p = sub.add_parser("scenario", parents=[common], help="check scenario files, export schema",
                       description="Scenario files: validate them, export the JSON schema, "
                                   "show every resolved field.")
    ssub = p.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    q = ssub.add_parser("check", parents=[common], help="validate scenario files",
                        description="Validate scenario files: prints OK and a one-line summary "
                                    "per valid file, or every problem (file: field.path: what "
                                    "is wrong). Exit 0 if all are valid, 2 otherwise.")
    q.add_argument("files", metavar="FILE", nargs="+", help="scenario .toml file(s)")
    q.set_defaults(handler=_dispatch("scenario check"))
    q = ssub.add_parser("schema", parents=[common], help="JSON schema of a scenario file")
    q.add_argument("-o", "--output", metavar="FILE", default=None,
                   help="output file (default: stdout)")
    q.set_defaults(handler=_dispatch("scenario schema"))
    q = ssub.add_parser("resolve", parents=[common],
                        help="every field resolved (scenario.resolved.json)")
    q.add_argument("file", metavar="FILE", help="scenario .toml file")
    q.add_argument("-o", "--output", metavar="FILE", default=None,
                   help="output file (default: stdout)")
    q.set_defaults(handler=_dispatch("scenario resolve"))
    q = ssub.add_parser("chain", parents=[common], help="write a chain of N followers",
                        description="Write a scenario: the base's header, defaults and leader, "
                                    "then followers F1..FN, each following the one before, "
                                    "starting by the offset rule.")
    q.add_argument("n", metavar="N", type=int, help="number of followers")
    q.add_argument("--base", metavar="FILE", required=True, help="base scenario file")
    q.add_argument("-o", "--output", metavar="FILE", default=None,
                   help="output file (default: stdout)")
    q.set_defaults(handler=_dispatch("scenario chain"))

    p = sub.add_parser("metrics", parents=[common], help="the model of metrics.json",
                       description="metrics.json: export its JSON Schema, check run "
                                   "directories against its model.")
    msub = p.add_subparsers(dest="metrics_command", metavar="ACTION", required=True)
    q = msub.add_parser("schema", parents=[common], help="JSON Schema of metrics.json",
                        description="Write the JSON Schema of metrics.json (the committed "
                                    "docs/metrics.schema.json is this output).")
    q.add_argument("-o", "--output", metavar="FILE", default=None,
                   help="output file (default: stdout)")
    q.set_defaults(handler=_dispatch("metrics schema"))
    q = msub.add_parser("check", parents=[common], help="check run directories' metrics.json",
                        description="Read each run directory's metrics.json into its model: "
                                    "OK, or the file and the field that do not fit (another "
                                    "schema version included). Exit 0 if all fit, 2 otherwise.")
    q.add_argument("runs", metavar="RUN", nargs="+", help="run directory (or metrics.json)")
    q.set_defaults(handler=_dispatch("metrics check"))

    p = sub.add_parser("analyze", parents=[common], help="string stability of a scenario",
                       description="Linearised sampled-data string-stability analysis: per "
                                   "follower sup |H|, its frequency, the amplification after k "
                                   "cars, a verdict and a magnitude plot.")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario file")
    p.add_argument("--plot", metavar="FILE", default=None,
                   help="magnitude plot (default: <name>-string-stability.png)")
    p.add_argument("--json", metavar="FILE", default=None, help="also write the figures as JSON")
    p.set_defaults(handler=_dispatch("analyze"))

    add_soak_parser(sub, common).set_defaults(handler=_dispatch("soak"))
    add_chaos_parser(sub, common).set_defaults(handler=_dispatch("chaos"))
    return parser


def _configure_logging(level_name: str) -> None:
    level = getattr(logging, level_name.upper(), logging.WARNING)
    logging.basicConfig(level=level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)


def main(argv: Sequence[str] | None = None) -> int:
    """Parse `argv` (default: ``sys.argv[1:]``), run the subcommand, return its exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exc:  # --help, --version (0) or a usage error (2)
        return int(exc.code) if isinstance(exc.code, int) else ExitCode.INVALID
    if not hasattr(args, "log_level"):
        args.log_level = "warning"
    if getattr(args, "command", None) == "run" and args.scenario is None:
        args.scenario = _default_scenario()
    _configure_logging(args.log_level)
    log.debug("formation %s: %s", __version__, vars(args))
    try:
        return int(args.handler(args))
    except KeyboardInterrupt:
        print("formation: interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
