"""Property-based fuzzing of scenario files, structure-aware: start from the shipped paper
scenario and change one value's type or range, drop a key or add one. ``formation scenario
check`` must answer 0, or 2 with every problem naming a field; never a traceback. A file that
passes must run (``formation run --inprocess --duration 1``) or be refused with exit 2.

The default suite draws few cases (profile ``fuzz-default``); the slow test many
(``fuzz-slow``)."""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formation.cli.app import main
from formation.scenario.document import packaged_scenario
from formation.scenario.toml_out import dumps_toml

PAPER = packaged_scenario("paper")
BASE: dict[str, Any] = tomllib.loads(PAPER.read_text())

settings.register_profile("fuzz-default", max_examples=25, deadline=None,
                          suppress_health_check=[HealthCheck.function_scoped_fixture])
settings.register_profile("fuzz-slow", max_examples=400, deadline=None,
                          suppress_health_check=[HealthCheck.function_scoped_fixture])


def _paths(d: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path to a value of the document (tables, arrays of tables, scalars)."""
    out = [prefix] if prefix else []
    if isinstance(d, dict):
        for k, v in d.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out += _paths(v, (*prefix, i))
    return out


PATHS = _paths(BASE)
VALUES = st.one_of(
    st.booleans(), st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1e-300, 1e300, 1e12, 1e18, -0.0]),
    st.text(max_size=40), st.lists(st.integers(), max_size=4),
    st.dictionaries(st.sampled_from(["x", "id", "kind"]), st.integers(), max_size=2),
)


@st.composite
def mutated(draw: st.DrawFn) -> dict[str, Any]:
    doc = _copy(BASE)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS))
        parent = _at(doc, path[:-1])
        if parent is None:
            continue
        key = path[-1]
        how = draw(st.sampled_from(["value", "drop", "unknown key"]))
        if isinstance(parent, list) and not (isinstance(key, int) and key < len(parent)):
            continue  # an earlier mutation shortened this list
        if how == "value":
            parent[key] = draw(VALUES)
        elif how == "drop":
            if isinstance(parent, dict):
                parent.pop(key, None)  # an earlier mutation may have dropped it already
            else:
                del parent[key]
        elif isinstance(parent, dict):
            parent[draw(st.sampled_from(["extra", "durations", "Id"]))] = draw(VALUES)
    return doc


def _copy(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _copy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_copy(v) for v in d]
    return d


def _at(d: Any, path: tuple[Any, ...]) -> Any:
    for k in path:
        try:
            d = d[k]
        except (KeyError, IndexError, TypeError):
            return None
    return d if isinstance(d, dict | list) else None


def _check_one(doc: dict[str, Any], path: Path, capsys: pytest.CaptureFixture[str]) -> int:
    try:
        path.write_text(dumps_toml(doc))
    except (TypeError, ValueError):
        return -1  # not representable as TOML (e.g. a list of mixed tables): not a file
    capsys.readouterr()
    code = main(["scenario", "check", str(path)])
    out = capsys.readouterr()
    assert code in (0, 2), (code, out)
    assert "Traceback" not in out.out + out.err
    if code == 2:
        problems = [ln.strip() for ln in (out.out + out.err).splitlines()
                    if ln.strip().startswith(str(path) + ":")]
        assert problems, out
        for line in problems:  # "FILE: field.path: message", a car's id noted: "cars[1] (F1)"
            field = re.sub(r" \([^)]*\)", "", line[len(str(path)) + 1:].split(":", 1)[0])
            assert field.strip() and " " not in field.strip(), line
    return code


def _property(doc: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "fuzz.toml"
    if _check_one(doc, f, capsys) == 0:
        out = tmp_path / "run"
        code = main(["run", str(f), "--inprocess", "--duration", "1", "--out", str(out)])
        text = capsys.readouterr()
        assert code in (0, 2, 5), (code, text)  # 5: a car did not recover (a legal outcome)
        assert "Traceback" not in text.out + text.err


@settings(settings.get_profile("fuzz-default"))
@given(doc=mutated())
def test_fuzzed_scenarios_are_checked_without_a_traceback(
        doc: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _property(doc, tmp_path, capsys)


@pytest.mark.slow
@settings(settings.get_profile("fuzz-slow"))
@given(doc=mutated())
def test_fuzzed_scenarios_many(doc: dict[str, Any], tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    _property(doc, tmp_path, capsys)


@pytest.mark.parametrize("duration", [1e12, 1e300, math.inf])
def test_a_duration_beyond_memory_is_refused_naming_the_field(
        duration: float, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # 1e12 s passed the check and then failed allocating 178 PiB in the harness
    doc = _copy(BASE)
    doc["scenario"]["duration_s"] = duration
    f = tmp_path / "long.toml"
    f.write_text(dumps_toml(doc))
    assert main(["scenario", "check", str(f)]) == 2
    assert "scenario.duration_s" in capsys.readouterr().out
    assert main(["run", str(f), "--inprocess", "--out", str(tmp_path / "r")]) == 2
    assert not (tmp_path / "r").exists()


def test_a_duration_override_beyond_memory_is_refused(capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    assert main(["run", str(PAPER), "--inprocess", "--duration", "1e12"]) == 2
    assert "--duration" in capsys.readouterr().err
