"""The command line's side of the runtime settings (`formation.settings`).

- `with_settings`: a command handler that needs the settings gets them read once, when the
  command starts; a bad ``FORMATION_*`` variable is reported on stderr, naming it, and the command
  exits with ``ExitCode.INVALID`` before anything starts.
- ``formation settings``: every variable and the value this environment gives it.
- ``formation settings --markdown``: the reference ``docs/settings.md``, generated from the model.
"""

from __future__ import annotations

import argparse
import functools
import sys
import typing
from collections.abc import Callable
from typing import Any, Literal

from pydantic.fields import FieldInfo

from formation.exit_codes import ExitCode
from formation.settings import (
    COMPOSE_VARIABLES,
    VALUE_RULES,
    Settings,
    SettingsError,
    env_name,
    env_text,
    load_settings,
)

Handler = Callable[[argparse.Namespace, Settings], int]
_INTRO = """\
# Runtime settings

Generated from `formation/settings.py` by `formation settings --markdown`; do not edit by hand
(tests/test_settings.py fails when this file differs from the generator's output).

Every formation process reads these environment variables once, when it starts, and refuses to
start (exit code 2, the variable named) when one is invalid or when a `FORMATION_*` variable is
not one of them. `formation run` starts its recorder and cars with its own settings and the run's
bus (endpoints, mode, lease, PKI) set in them. Command-line flags win over the environment; for a
Zenoh session the order is: defaults < the scenario's `[bus]` < the environment < flags.
`formation settings` prints the value every variable has in the current environment.

Values:

"""
_COMPOSE = """
## Read by docker compose, not by formation

The files `formation compose` writes interpolate these on the host; formation accepts them in
its environment and ignores them.
"""


def with_settings(handler: Handler) -> Callable[[argparse.Namespace], int]:
    """``handler(args, settings)`` as a ``cli_<name>(args)`` handler that reads the settings."""

    @functools.wraps(handler)
    def run(args: argparse.Namespace) -> int:
        try:
            settings = load_settings()
        except SettingsError as exc:
            name = getattr(args, "command", None) or "formation"
            for line in exc.problems:
                print(f"formation {name}: {line}", file=sys.stderr)
            return ExitCode.INVALID
        return handler(args, settings)

    return run


def _unit(name: str) -> str:
    return " (ms)" if name.endswith("_ms") else " (s)" if name.endswith("_s") else ""


def _bounds(field: FieldInfo) -> str:
    """``>= -1``, ``100..600000``, ``> 0`` from the field's constraints."""
    c = {k: getattr(m, k) for m in field.metadata for k in ("ge", "gt", "le", "lt")
         if getattr(m, k, None) is not None}
    if "ge" in c and "le" in c:
        return f" {c['ge']}..{c['le']}"
    return "".join(f" {op} {c[k]}" for k, op in (("ge", ">="), ("gt", ">"), ("le", "<="),
                                                  ("lt", "<")) if k in c)


def type_text(name: str, field: FieldInfo) -> str:
    """The type of a setting as the reference states it (its kind, range and unit)."""
    extra = field.json_schema_extra
    if isinstance(extra, dict) and "kind" in extra:
        return str(extra["kind"])
    args = [a for a in typing.get_args(field.annotation) if a is not type(None)]
    base = args[0] if len(args) == 1 else field.annotation
    if base is bool:
        return "boolean"
    if typing.get_origin(base) is Literal:
        words = [str(a) for a in typing.get_args(base)]
        return ", ".join(words[:-1]) + " or " + words[-1]
    kinds: dict[Any, str] = {int: "integer", float: "number"}
    kind = kinds.get(base) or str(getattr(base, "__name__", base))
    return f"{kind}{_bounds(field)}{_unit(name)}"


def default_text(field: FieldInfo) -> str:
    """The default as the text of its variable (``unset`` for none)."""
    return "unset" if field.default is None else env_text(field.default)


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def settings_markdown() -> str:
    """``docs/settings.md``: every variable with its type, default and meaning."""
    lines = [
        *_INTRO.splitlines(),
        *(f"- {rule}" for rule in VALUE_RULES),
        "",
        "| Variable | Type | Default | Meaning |",
        "|---|---|---|---|",
    ]
    for name, field in Settings.model_fields.items():
        default = default_text(field)
        lines.append(f"| `{env_name(name)}` | {_cell(type_text(name, field))} | "
                     f"{default if default == 'unset' else f'`{default}`'} | "
                     f"{_cell(field.description or '')} |")
    lines += [
        *_COMPOSE.splitlines(),
        "| Variable | Meaning |",
        "|---|---|",
        *(f"| `{name}` | {_cell(text)} |" for name, text in COMPOSE_VARIABLES.items()),
    ]
    return "\n".join(lines) + "\n"


def _current(settings: Settings) -> list[str]:
    """``VARIABLE=value`` per setting, with where the value comes from."""
    out = []
    for name in Settings.model_fields:
        value = getattr(settings, name)
        where = "environment" if name in settings.model_fields_set else "default"
        out.append(f"{env_name(name)}={'unset' if value is None else env_text(value)}  ({where})")
    return out


def cli_settings(args: argparse.Namespace) -> int:
    """``formation settings [--markdown]``: the settings this environment gives (exit 2 when
    one is invalid), or the reference ``docs/settings.md`` (whatever the environment)."""
    if getattr(args, "markdown", False):
        sys.stdout.write(settings_markdown())
        return ExitCode.OK
    return _show(args)


@with_settings
def _show(args: argparse.Namespace, settings: Settings) -> int:
    sys.stdout.write("\n".join(_current(settings)) + "\n")
    return ExitCode.OK
