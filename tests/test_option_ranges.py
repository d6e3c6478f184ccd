"""``formation scenario check`` accepts a car option exactly when a car accepts it.

The ranged options are read from their one declaration (`agents.config.options_of`), not from a
list in this file: a new option with a range is tested without touching this file. For each
bound, a value on the inside (the bound itself when closed) and one just outside is written
into a scenario file and checked with the CLI; independently, the same value is put into the
cars of a valid configuration, which is built and driven by the one-process harness. The two
verdicts must agree, and a rejection must name the field.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

from agents import config as ac
from agents.harness import simulate
from formation.cli.app import main
from formation.scenario.document import load_scenario

BASE = """
[scenario]
name = "ranges"
duration_s = 0.3
control_rate_hz = 200.0
publish_rate_hz = 100.0

[reference]
kind = "circle"

{defaults}

[[cars]]
id = "L"
role = "leader"
initial = {{ x_m = 4.0, y_m = 0.0, theta_rad = 1.5707963267948966, v_mps = {v0} }}
{leader}

[[cars]]
id = "F1"
role = "follower"
follows = "L"
initial = {{ x_m = 4.3, y_m = -0.4, theta_rad = 1.5707963267948966, v_mps = {v0} }}
{follower}
"""


def _ranged() -> list[tuple[str | None, ac.OptionSpec]]:
    """(car table or None for a top-level car field, spec) of every option with a range."""
    tables: list[tuple[str | None, type]] = [(None, ac.CarConfig), *ac.CAR_TABLES.items()]
    return [(t, s) for t, cls in tables for s in ac.options_of(cls).values() if s.bounds]


def _values(spec: ac.OptionSpec) -> list[tuple[Any, bool]]:
    """(value, inside the declared range) just at and across each bound."""
    out: list[tuple[Any, bool]] = []
    is_int = spec.base is int
    for op, b in spec.bounds.items():
        step = 1 if is_int else 1e-3 * max(1.0, abs(b))
        sign = 1 if op in ("ge", "gt") else -1  # the inside is above a lower bound
        if op in ("ge", "le"):
            out += [(b, True), (b - sign * step, False)]
        else:
            out += [(b + sign * step, True), (b, False)]
    return [(int(v) if is_int else float(v), inside) for v, inside in out]


CASES = [
    pytest.param(table, spec, value, inside,
                 id=f"{table or 'car'}.{spec.name}={value!r}")
    for table, spec in _ranged()
    for value, inside in _values(spec)
]


def _toml(table: str | None, name: str, value: Any, where: str, v0: float = 0.0) -> str:
    """The scenario with ``[cars.<table>] name = value`` in both cars or in [defaults.car].

    Both cars start at rest (``v0``), so that every speed limit in range admits the start.
    """
    line = f"{name} = {value!r}"
    body = f"[cars.{table}]\n{line}" if table else line
    if where == "defaults":
        head = "[defaults.car]\n" + (f"{table} = {{ {line} }}" if table else line)
        return BASE.format(defaults=head, leader="", follower="", v0=v0)
    return BASE.format(defaults="", leader=body, follower=body, v0=v0)


def _car_verdict(table: str | None, name: str, value: Any) -> str | None:
    """None when cars built with this value run; else the car's error message."""
    base = load_scenario_text(_toml(None, "delay_s", 0.5, "car")).to_sim_config()
    try:
        cars = []
        for c in base.cars:
            if table is None:
                cars.append(dataclasses.replace(c, **{name: value}))
            else:
                sub = dataclasses.replace(getattr(c, table), **{name: value})
                cars.append(dataclasses.replace(c, **{table: sub}))
        simulate(dataclasses.replace(base, cars=tuple(cars)))
    except ValueError as exc:
        return str(exc)
    return None


_TMP: list[Path] = []


def load_scenario_text(text: str) -> Any:
    path = _TMP[0] / "base.toml"
    path.write_text(text, encoding="utf-8")
    return load_scenario(path)


@pytest.fixture(autouse=True)
def _tmp(tmp_path: Path) -> Any:
    _TMP[:] = [tmp_path]
    yield


def test_the_declaration_has_ranged_options_in_every_kind_of_table() -> None:
    tables = {t for t, _ in _ranged()}
    assert {None, "observer", "controller", "follower", "reconstruction", "limits"} <= tables
    assert ac.options_of(ac.ReconstructionOptions)["degree"].le == ac.MAX_FIT_DEGREE


@pytest.mark.parametrize("table, spec, value, inside", CASES)
def test_check_rejects_exactly_what_a_car_rejects(
    table: str | None, spec: ac.OptionSpec, value: Any, inside: bool, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    car_error = _car_verdict(table, spec.name, value)
    dotted = f"{table}.{spec.name}" if table else spec.name
    for where in ("car", "defaults"):
        path = tmp_path / f"{where}.toml"
        path.write_text(_toml(table, spec.name, value, where), encoding="utf-8")
        code = main(["scenario", "check", str(path)])
        out = capsys.readouterr().out
        assert (code == 0) == (car_error is None), (
            f"{dotted} = {value!r} ({where}): check exit {code}, car error {car_error!r}\n{out}")
        if car_error is not None:
            assert f".{dotted}:" in out, out  # the check names the field ...
            assert spec.name in car_error  # ... and so does the car
    if not inside:
        assert car_error is not None, f"{dotted} = {value!r} is outside its declared range"


@pytest.mark.parametrize("role_table", ["leader", "follower"])
def test_a_law_that_reads_z1_needs_a_disturbance_state(
    role_table: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """disturbance_order = 0 is in range, but both laws read z1: only a follower with
    use_disturbance = false (which drops z anyway) runs with it."""
    obs = "[cars.observer]\ndisturbance_order = 0"
    tables = {"leader": obs if role_table == "leader" else "",
              "follower": obs if role_table == "follower" else ""}
    path = tmp_path / "s.toml"
    path.write_text(BASE.format(defaults="", v0=0.0, **tables), "utf-8")
    assert main(["scenario", "check", str(path)]) == 2
    out = capsys.readouterr().out
    car = "cars[0] (L)" if role_table == "leader" else "cars[1] (F1)"
    assert f"{car}.observer.disturbance_order: a {role_table} that uses" in out, out
    if role_table == "follower":
        tables["follower"] += "\n[cars.follower]\nuse_disturbance = false"
        path.write_text(BASE.format(defaults="", v0=0.0, **tables), "utf-8")
        assert main(["scenario", "check", str(path)]) == 0, capsys.readouterr().out
        simulate(load_scenario(path).to_sim_config())  # runs with p = 0


TIMING_CASES = [
    pytest.param(spec, value, inside, id=f"scenario.{spec.name}={value!r}")
    for spec in ac.options_of(ac.TimingConfig).values() if spec.bounds
    for value, inside in _values(spec)
]


def _scenario_toml(name: str, value: Any) -> str:
    """The scenario with ``[scenario] name = value`` (replacing the line if BASE has one)."""
    lines = BASE.format(defaults="", leader="", follower="", v0=0.0).splitlines()
    mine = f"{name} = {value!r}"
    for i, line in enumerate(lines):
        if line.startswith(f"{name} = "):
            lines[i] = mine
            break
    else:
        lines.insert(lines.index('name = "ranges"') + 1, mine)
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("spec, value, inside", TIMING_CASES)
def test_check_rejects_exactly_the_timing_a_run_rejects(
    spec: ac.OptionSpec, value: Any, inside: bool, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The same for the ranged ``[scenario]`` timing options (every car runs with them)."""
    base = load_scenario_text(BASE.format(defaults="", leader="", follower="", v0=0.0))
    base = base.to_sim_config()
    try:
        simulate(dataclasses.replace(base, timing=dataclasses.replace(base.timing,
                                                                      **{spec.name: value})))
        run_error = None
    except ValueError as exc:
        run_error = str(exc)
    path = tmp_path / "s.toml"
    path.write_text(_scenario_toml(spec.name, value), encoding="utf-8")
    code = main(["scenario", "check", str(path)])
    out = capsys.readouterr().out
    assert (code == 0) == (run_error is None), (
        f"{spec.name} = {value!r}: check exit {code}, run error {run_error!r}\n{out}")
    if run_error is not None:
        assert spec.name in out and spec.name in run_error, (out, run_error)
    if not inside:
        assert run_error is not None, f"{spec.name} = {value!r} is outside its declared range"
