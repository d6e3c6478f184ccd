"""``formation scenario check | schema | resolve | chain``: scenario files from the command
line."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tomllib
from pathlib import Path

from formation.exit_codes import ExitCode
from formation.scenario.chain import chain_text
from formation.scenario.document import ScenarioError, json_schema, load_scenario, parse_scenario

log = logging.getLogger("formation.cli")


# --------------------------------------------------------------------------- scenario group
def cli_check(args: argparse.Namespace) -> int:
    """``formation scenario check FILE...``: OK + a one-line summary per valid file, else errors.

    Everything goes to stdout: ``OK   FILE: summary`` or ``FAIL FILE`` followed by one indented
    ``FILE: field.path: problem`` line per problem.

    Returns 0 when every file is valid, 2 otherwise (every file is checked).
    """

    failed = 0
    for name in args.files:
        try:
            scn = load_scenario(name)
            scn.to_sim_config()  # resolves initial states: a failure here is a scenario error
        except ScenarioError as exc:
            failed += 1
            print(f"FAIL {name}")
            for line in str(exc).splitlines():
                print(f"  {line}")
            continue
        except ValueError as exc:
            failed += 1
            print(f"FAIL {name}")
            print(f"  {name}: {exc}")
            continue
        print(f"OK   {name}: {scn.summary()}")
    if len(args.files) > 1:
        print(f"{len(args.files) - failed} of {len(args.files)} scenario file(s) valid")
    return ExitCode.INVALID if failed else ExitCode.OK


def _write_json(obj: object, output: str | None) -> None:
    text = json.dumps(obj, indent=2, sort_keys=False) + "\n"
    if output in (None, "-"):
        sys.stdout.write(text)
    else:
        Path(output).write_text(text, encoding="utf-8")
        log.info("wrote %s", output)


def cli_schema(args: argparse.Namespace) -> int:
    """``formation scenario schema [-o FILE]``: the JSON schema of a scenario file."""

    try:
        _write_json(json_schema(), args.output)
    except OSError as exc:
        print(f"formation scenario schema: {exc}", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK


def cli_resolve(args: argparse.Namespace) -> int:
    """``formation scenario resolve FILE [-o FILE]``: every field resolved, as JSON."""

    try:
        data = load_scenario(args.file).resolved_dict()
    except (ScenarioError, ValueError) as exc:
        print(str(exc), file=sys.stderr)
        return ExitCode.INVALID
    try:
        _write_json(data, args.output)
    except OSError as exc:
        print(f"formation scenario resolve: {exc}", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK


def cli_chain(args: argparse.Namespace) -> int:
    """Write the chain scenario to ``args.output`` (stdout when None); 0, 1 (I/O) or 2."""

    base_path = Path(args.base)
    try:
        load_scenario(base_path)  # the base itself must be valid
        base = tomllib.loads(base_path.read_text(encoding="utf-8"))
        text = chain_text(base, args.n, str(args.base))
        parse_scenario(tomllib.loads(text), "<generated chain>").to_sim_config()
    except ScenarioError as exc:
        print(str(exc), file=sys.stderr)
        return ExitCode.INVALID
    except (ValueError, OSError, tomllib.TOMLDecodeError) as exc:
        print(f"formation scenario chain: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    if args.output is None:
        sys.stdout.write(text)
        return ExitCode.OK
    try:
        Path(args.output).write_text(text, encoding="utf-8")
    except OSError as exc:
        print(f"formation scenario chain: {exc}", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK
