"""Dotted-path overrides of a scenario file's structure, and a TOML writer for the result.

A path walks the scenario file as parsed (``tomllib``): table keys by name, list entries by index
(``links.0.impairment.loss.p``) and, in ``cars``, entries by their ``id`` (``cars.F1.delay_s``).
A missing table on the way is created (``cars.F1.limits.v_max_mps`` on a car without
``[cars.limits]``); the result is validated by the scenario model as a whole
(``formation.scenario.document.parse_scenario``), which names a misspelt field and suggests the
right one.

Values on a command line (``--set PATH=V1,V2``) are TOML values (``0.05``, ``"uniform"``,
``true``, ``[1, 2]``); a bare word that is not TOML is taken as a string (``kind=uniform``).
Commas inside brackets or quotes do not split.

Only this module knows the path syntax; sweeps (``formation/sweep/runner.py``) and the Python API
(``formation/api.py``) use it.
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from formation.scenario.document import Scenario, ScenarioError, parse_scenario

ID_LISTS = ("cars",)  # lists whose entries may be chosen by their "id" field


class OverrideError(ValueError):
    """A path or value that cannot be applied; the message names it."""


# ------------------------------------------------------------------------------ parsing
def parse_value(text: str) -> Any:
    """A TOML value, or the text itself if it is not one (a bare word)."""
    s = text.strip()
    if not s:
        raise OverrideError("empty value")
    try:
        return tomllib.loads(f"v = {s}")["v"]
    except tomllib.TOMLDecodeError:
        if any(ch in s for ch in "[]{}\"'="):
            raise OverrideError(f"{s!r} is not a TOML value") from None
        return s


def split_values(text: str) -> list[str]:
    """Split ``V1,V2,...`` at commas outside brackets and quotes."""
    out: list[str] = []
    cur: list[str] = []
    depth, quote = 0, ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur))
    return out


def parse_set(text: str) -> tuple[str, list[Any]]:
    """``PATH=V1,V2,...`` -> (path, [values]); OverrideError naming what is wrong."""
    path, sep, values = text.partition("=")
    path = path.strip()
    if not sep or not path:
        raise OverrideError(f"--set {text!r}: expected PATH=V1,V2,...")
    if any(not seg for seg in path.split(".")):
        raise OverrideError(f"--set {text!r}: empty segment in the path {path!r}")
    try:
        vals = [parse_value(v) for v in split_values(values)]
    except OverrideError as exc:
        raise OverrideError(f"--set {path}: {exc}") from None
    if len({repr(v) for v in vals}) != len(vals):
        raise OverrideError(f"--set {path}: a value is repeated")
    return path, vals


# ------------------------------------------------------------------------------ applying
def _step(node: Any, seg: str, done: str) -> tuple[Any, Any]:
    """The container holding ``seg`` under ``node`` and the key/index to use in it."""
    where = done or "the scenario file"
    if isinstance(node, list):
        if seg.lstrip("-").isdigit():
            i = int(seg)
            if not 0 <= i < len(node):
                raise OverrideError(f"{where} has {len(node)} entries (index 0..{len(node) - 1}), "
                                    f"not {seg}")
            return node, i
        if done.split(".")[-1] in ID_LISTS:
            ids = [e.get("id") for e in node if isinstance(e, Mapping)]
            if seg in ids:
                return node, ids.index(seg)
            known = ", ".join(map(str, ids))
            raise OverrideError(f"{where} has no entry with id {seg!r} (ids: {known})")
        raise OverrideError(f"{where} is a list: choose an entry by index, not {seg!r}")
    if isinstance(node, dict):
        return node, seg
    raise OverrideError(f"{where} is a value ({node!r}), it has no field {seg!r}")


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of ``data`` with every ``path: value`` set (see the module docstring)."""
    out = copy.deepcopy(dict(data))
    for path, value in overrides.items():
        segs = path.split(".")
        if any(not s for s in segs):
            raise OverrideError(f"{path}: empty segment in the path")
        node: Any = out
        done = ""
        try:
            for seg in segs[:-1]:
                container, key = _step(node, seg, done)
                if isinstance(container, dict) and key not in container:
                    container[key] = {}
                node = container[key]
                done = f"{done}.{seg}" if done else seg
            container, key = _step(node, segs[-1], done)
        except OverrideError as exc:
            raise OverrideError(f"{path}: {exc}") from None
        container[key] = copy.deepcopy(value)
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """A scenario file as parsed; ScenarioError (naming the file) if unreadable."""
    name = str(path)
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(name, ["file not found"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(name, [f"cannot read: {exc}"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(name, [f"TOML syntax error: {exc}"]) from None


def scenario_with(path: str | Path, overrides: Mapping[str, Any]) -> tuple[Scenario, dict]:
    """The scenario file at ``path`` with ``overrides`` applied, validated; and its data.

    Raises ScenarioError naming the file (with the overrides) and every problem.
    """
    data = read_toml(path)
    try:
        new = apply_overrides(data, overrides)
    except OverrideError as exc:
        raise ScenarioError(str(path), [str(exc)]) from None
    label = str(path) if not overrides else (
        f"{path} with " + " ".join(f"{k}={v!r}" for k, v in overrides.items()))
    scn = parse_scenario(new, label)
    scn.to_sim_config()  # resolves initial states: a problem here is the scenario's
    return scn, new


