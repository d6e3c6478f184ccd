"""Error formatting of scenario files: one ``FIELD.PATH: what is wrong`` line per problem.

`problems` turns a pydantic ``ValidationError`` into those lines, located in the raw TOML data
(car ids beside ``cars[i]``, discriminator tags dropped, "did you mean" for a misspelt field, a
problem of ``[defaults.car]`` reported once there instead of once per car).
"""

from __future__ import annotations

import difflib
import re
import typing
from collections.abc import Mapping, Sequence
from typing import Any

from pydantic import BaseModel, ValidationError

_SUBPATH_RE = re.compile(r"^([a-z_][a-z0-9_.]*): (.*)$", re.S)  # "field.path: problem" messages


class ScenarioError(ValueError):
    """Every problem of one scenario file; ``str()`` is one line per problem.

    Attributes
    ----------
    source : str
        The file name (or ``"<scenario>"``).
    problems : list[str]
        ``FIELD.PATH: message`` per problem (without the file name).
    """

    def __init__(self, source: str, problems: Sequence[str]) -> None:
        self.source = source
        self.problems = list(problems)
        super().__init__("\n".join(f"{source}: {p}" for p in self.problems))


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic model classes an annotation can hold (through Optional, list, unions)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out.extend(_models_in(arg))
    return out


def _allowed_fields(loc: Sequence[int | str], raw: Any, root: type[BaseModel]) -> list[str]:
    """Field names allowed where the unknown field at `loc` was found (empty if unknown)."""
    candidates: list[type[BaseModel]] = [root]
    node = raw
    for key in loc[:-1]:
        if isinstance(key, int):
            node = node[key] if isinstance(node, list) and 0 <= key < len(node) else None
            continue
        nxt: list[type[BaseModel]] = []
        for m in candidates:
            for fname, f in m.model_fields.items():
                if key in (fname, f.alias):
                    nxt.extend(_models_in(f.annotation))
        if not nxt and isinstance(node, Mapping) and node.get("kind") == key:
            continue  # discriminator tag inserted by pydantic
        node = node.get(key) if isinstance(node, Mapping) else None
        if len(nxt) > 1 and isinstance(node, Mapping) and "kind" in node:
            nxt = [m for m in nxt if "kind" in m.model_fields
                   and node["kind"] in typing.get_args(m.model_fields["kind"].annotation)] or nxt
        candidates = nxt
    names: list[str] = []
    for m in candidates[:1]:
        names.extend(f.alias or fname for fname, f in m.model_fields.items())
    return names


def _format_loc(loc: Sequence[int | str], raw: Any) -> tuple[str, str]:
    """(dotted path, car note) from a pydantic loc, dropping discriminator tags."""
    parts: list[str] = []
    node = raw
    note = ""
    for key in loc:
        if isinstance(node, Mapping) and isinstance(key, str) and key not in node \
                and node.get("kind") == key:
            continue  # the tag pydantic adds for a discriminated union
        if isinstance(key, int):
            parts[-1:] = [f"{parts[-1]}[{key}]"] if parts else [f"[{key}]"]
            if len(parts) == 1 and parts[0].startswith("cars[") and isinstance(node, list) \
                    and 0 <= key < len(node) and isinstance(node[key], Mapping) \
                    and isinstance(node[key].get("id"), str):
                note = f" ({node[key]['id']})"
        else:
            key = "from" if key == "from_" else key
            parts.append(key)
        if isinstance(node, Mapping):
            node = node.get(key if key != "from_" else "from")
        elif isinstance(node, list) and isinstance(key, int) and 0 <= key < len(node):
            node = node[key]
        else:
            node = None
    path = ".".join(parts)
    if note and path.startswith("cars["):
        head, _, tail = path.partition(".")
        path = f"{head}{note}" + (f".{tail}" if tail else "")
    return path or "(top level)", note


def _from_defaults(loc: Sequence[int | str], raw: Any) -> bool:
    """True when the value at cars[i].<rest> was absent in the car's table (came from defaults)."""
    if len(loc) < 3 or loc[0] != "cars" or not isinstance(loc[1], int):
        return False
    cars = raw.get("cars") if isinstance(raw, Mapping) else None
    if not isinstance(cars, list) or not 0 <= loc[1] < len(cars):
        return False
    node: Any = cars[loc[1]]
    for key in loc[2:]:
        if isinstance(node, Mapping) and key in node:
            node = node[key]
        elif isinstance(node, list) and isinstance(key, int) and 0 <= key < len(node):
            node = node[key]
        else:
            return True
        if not isinstance(node, Mapping | list):
            return False
    return False


def problems(exc: ValidationError, raw: Any, root: type[BaseModel]) -> list[str]:
    """One ``FIELD.PATH: message`` per error of ``exc``, located in the raw data ``raw``.

    ``root`` is the model that was validated (for the fields allowed beside an unknown one).
    """
    out: list[str] = []
    has_defaults_error = any(e["loc"][:2] == ("defaults", "car") for e in exc.errors())
    for err in exc.errors():
        loc = err["loc"]
        if not loc and err["type"] == "value_error":
            continue  # the formation checks: parse_scenario reports them from the raw data
        if has_defaults_error and _from_defaults(loc, raw):
            continue  # reported once, at defaults.car.<field>
        path, _ = _format_loc(loc, raw)
        msg = err["msg"]
        kind = err["type"]
        if kind == "value_error":
            msg = msg.removeprefix("Value error, ")
        if kind == "extra_forbidden":
            field = str(loc[-1]) if loc else ""
            allowed = _allowed_fields(loc, raw, root)
            close = difflib.get_close_matches(field, allowed, n=1, cutoff=0.7)
            msg = "unknown field" + (f" (did you mean {close[0]!r}?)" if close else "")
            if allowed:
                msg += f"; allowed: {', '.join(allowed)}"
        elif kind not in ("value_error", "missing", "model_type") and not isinstance(
            err.get("input"), Mapping | list
        ):
            msg = f"{msg} (got {err.get('input')!r})"
        for line in msg.split("\n"):
            if not line:
                continue
            m = _SUBPATH_RE.match(line) if kind == "value_error" else None
            if m:  # a check naming its field: "publish_rate_hz: must be ..."
                sub = f"{path}.{m.group(1)}" if path != "(top level)" else m.group(1)
                out.append(f"{sub}: {m.group(2)}")
            else:
                out.append(f"{path}: {line}")
    return list(dict.fromkeys(out))  # each problem once, in order
