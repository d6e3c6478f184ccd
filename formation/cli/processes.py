"""The processes of a distributed run, each its own ``formation`` command: ``car``,
``record`` and ``router``. Each reads its settings once, when it starts (`with_settings`), and
reports what stops it on stderr.

Each handler imports its own process's module when it runs, so that a car process does not load
the recorder's table library (pyarrow) nor the router's access-control log."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from bus.config import BusSettings
from bus.keys import RunKeys
from bus.session import StopFlag, install_signal_handlers, open_session
from formation.cli.ros2 import ros2_options, ros2_problems
from formation.cli.settings import with_settings
from formation.exit_codes import ExitCode
from formation.process.member import bus_settings_for, duration_override
from formation.scenario.document import ScenarioError, load_scenario
from formation.secure.layout import RECORDER as RECORDER_IDENTITY
from formation.secure.profile import pki_dir_from, secure_router_settings
from formation.settings import Settings

DEFAULT_RUN_ID = "default"  # ``formation car`` without --run-id


def _error(command: str, text: object) -> None:
    print(f"formation {command}: {text}", file=sys.stderr)


@with_settings
def cli_car(args: argparse.Namespace, settings: Settings) -> int:
    """``formation car``: run one car process. Exit 0 on a normal end or a requested stop."""
    from formation.process.car import EPOCH_WAIT_S, CarProcess
    from formation.process.restart import RestartArgs

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(exc, file=sys.stderr)
        return ExitCode.INVALID
    car_id = args.car
    if car_id not in scenario.car_ids:
        _error("car", f"{args.scenario}: no car {car_id!r}; cars: {', '.join(scenario.car_ids)}")
        return ExitCode.INVALID
    run_id = getattr(args, "run_id", None) or DEFAULT_RUN_ID
    try:
        bus = bus_settings_for(scenario, settings, car_id, args)
        duration = duration_override(getattr(args, "duration", None), settings)
        restart = RestartArgs.of(args)
        RunKeys(run_id)
        ros2 = ros2_options(scenario, args)
        clock_mode = getattr(args, "clock", None) or scenario.scenario.clock
        problems = ros2_problems(scenario, ros2, clock_mode, False, False)
        if problems:
            raise ValueError("; ".join(problems))
    except ValueError as exc:
        _error("car", exc)
        return ExitCode.INVALID
    stop = StopFlag()
    install_signal_handlers(stop)
    with open_session(bus) as session:
        proc = CarProcess(
            scenario, car_id, run_id, session, stop,
            supervised=bool(getattr(args, "supervised", False)),
            duration_s=duration,
            epoch_wait_s=(EPOCH_WAIT_S if getattr(args, "epoch_wait_s", None) is None
                          else float(args.epoch_wait_s)),
            clock_mode=clock_mode, restart=restart, lease_s=bus.lease_ms / 1000.0,
            settings=settings, ros2=ros2,
        )
        try:
            return proc.run()
        except TimeoutError as exc:
            _error("car", exc)
            return ExitCode.NOT_STARTED
        except Exception:  # noqa: BLE001 - logged in run(); exit code says it
            return ExitCode.FAILED


@with_settings
def cli_record(args: argparse.Namespace, settings: Settings) -> int:
    """``formation record``: conduct and record one run; exit 0 when every car finished."""
    from formation.process.recorder import ALIVE_TIMEOUT_S, Recorder

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(exc, file=sys.stderr)
        return ExitCode.INVALID
    run_id = args.run_id
    live_port = getattr(args, "live", None)
    try:
        bus: BusSettings = bus_settings_for(scenario, settings, RECORDER_IDENTITY, args)
        duration = duration_override(getattr(args, "duration", None), settings)
        RunKeys(run_id)
        check_live_port(live_port)
    except ValueError as exc:
        _error("record", exc)
        return ExitCode.INVALID
    out = Path(args.out)
    stop = StopFlag()
    install_signal_handlers(stop)
    with open_session(bus) as session:
        rec = Recorder(
            scenario, run_id, out, session, stop,
            supervised=bool(getattr(args, "supervised", False)), duration_s=duration,
            alive_timeout_s=float(getattr(args, "alive_timeout_s", None) or ALIVE_TIMEOUT_S),
            clock_mode=getattr(args, "clock", None) or scenario.scenario.clock,
            lease_s=bus.lease_ms / 1000.0, settings=settings, live_port=live_port,
        )
        if not (out / "scenario.toml").exists() and scenario.source is not None:
            rec.rundir.write_scenario(source=scenario.source)
            resolved = scenario.resolved_dict()
            if duration is not None:  # what the cars actually ran
                resolved["scenario"]["duration_s"] = float(duration)
            rec.rundir.write_resolved(resolved)
        try:
            return rec.run()
        except TimeoutError as exc:
            _error("record", exc)
            return ExitCode.NOT_STARTED


def check_live_port(port: int | None) -> None:
    """``--live PORT``: None (no live view) or 0..65535; ValueError naming the flag."""
    if port is not None and not 0 <= int(port) <= 65535:
        raise ValueError(f"--live: the port must be in 0..65535, got {port}")


@with_settings
def cli_router(args: argparse.Namespace, settings: Settings) -> int:
    """Entry of ``formation router --listen EP [--listen EP ...]``.

    Parameters
    ----------
    args : ``listen`` (list of endpoints, or one string), ``log_level`` (optional, e.g. "info").

    Returns
    -------
    int
        0 after a SIGINT or SIGTERM closed the router; 2 on invalid endpoints.
    """
    from formation.process.router import serve
    from formation.secure.acl_log import DenialCounter

    level = str(getattr(args, "log_level", None) or "warning").upper()
    logging.basicConfig(level=getattr(logging, level, logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    listen = args.listen
    if isinstance(listen, str):
        listen = [listen]
    listen = list(listen or [])
    bus = None
    pki = pki_dir_from(getattr(args, "pki", None), settings)
    if pki:
        if not getattr(args, "scenario", None):
            print("formation router: --pki needs --scenario FILE (the access control follows "
                  "its cars)", file=sys.stderr)
            return ExitCode.INVALID
        try:
            bus = secure_router_settings(listen, pki, load_scenario(args.scenario))
        except (ScenarioError, ValueError) as exc:
            print(f"formation router: {exc}", file=sys.stderr)
            return ExitCode.INVALID
    stop = install_signal_handlers()
    denials = None
    if bus is not None and getattr(args, "log_denials", True):
        denials = DenialCounter().start()
    try:
        serve(listen, stop, settings=bus)
    except ValueError as exc:
        print(f"formation router: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    finally:
        if denials is not None:
            denials.close()
    return ExitCode.OK
