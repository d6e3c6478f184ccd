"""TOML text from parsed scenario data: the one writer of generated scenario files.

Used by ``formation scenario chain`` (formation/scenario/chain.py), by sweeps for each job's file
(formation/sweep/runner.py) and by ``formation.run()`` (formation/api.py). ``tomllib`` reads TOML
but cannot write it, and the project adds no dependency for this: scenario data is plain tables,
arrays of tables, scalars and inline arrays, which this module writes so that
``tomllib.loads(dumps_toml(d)) == d`` (``None`` values are left out: TOML has no null, absent
means the default).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from typing import Any

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
# TOML basic strings forbid U+0000-U+001F and U+007F unescaped, and `"` and `\` unescaped
_MUST_ESCAPE = re.compile(r'[\x00-\x1f\x7f"\\]')
_SHORT_ESCAPES = {"\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r",
                  '"': '\\"', "\\": "\\\\"}


def _string(s: str) -> str:
    """A TOML basic string: ``"..."`` with the characters TOML forbids escaped."""
    return '"' + _MUST_ESCAPE.sub(
        lambda m: _SHORT_ESCAPES.get(m.group(), f"\\u{ord(m.group()):04X}"), s) + '"'


def _key(k: str) -> str:
    return k if _BARE_KEY.fullmatch(k) else _string(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()
                               if x is not None) + " }"
    raise ValueError(f"cannot write {type(v).__name__} to TOML: {v!r}")


def dumps_value(v: Any) -> str:
    """One value as TOML text (``0.05``, ``"normal"``, ``[1, 2]``)."""
    return _value(v)


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _emit(table: Mapping[str, Any], prefix: str, lines: list[str]) -> None:
    subs: list[tuple[str, Any]] = []
    for k, v in table.items():
        if v is None:
            continue
        if isinstance(v, Mapping) or _is_table_list(v):
            subs.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in subs:
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        if isinstance(v, Mapping):
            lines += ["", f"[{name}]"]
            _emit(v, name, lines)
        else:
            for entry in v:
                lines += ["", f"[[{name}]]"]
                _emit(entry, name, lines)


def dumps_toml(data: Mapping[str, Any], header: Iterable[str] = ()) -> str:
    """TOML text of ``data`` (``None`` values left out); ``header``: comment lines, without '#'."""
    lines = [f"# {h}" for h in header]
    _emit(data, "", lines)
    return "\n".join(lines).lstrip("\n") + "\n"
