"""metrics.json and its model (formation/analysis/metrics_model.py): the committed JSON Schema is
the model's, real run directories validate against it with an independent validator, a file of
another schema version or with a bad field is refused naming the file and the field, and no
numeric field is constant by construction.

The real runs (module fixture, about 40 s together): the paper pair distributed on the real
clock (3 s), the same with the leader's computer paused (4 s), chain5 in one process
(``formation run --inprocess``, 4 s) and, in one process, a three-car chain on an impaired link
with a pause of F1, a saturating F2 and a blend inside its 12 s.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
import types
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import jsonschema
import pytest
from pydantic import BaseModel

from formation.analysis.metrics_file import (
    MetricsFileError,
    load_metrics,
    parse_metrics,
    read_metrics,
)
from formation.analysis.metrics_model import (
    ECHO,
    EVENT,
    KINDS,
    ROLES,
    SCHEMA_VERSION,
    CarMetrics,
    Metrics,
    declared,
    metrics_schema,
    metrics_schema_text,
)
from formation.cli.app import main
from formation.rundir.directory import read_json
from formation.scenario.document import parse_scenario
from tests.helpers.e2e import ROOT, SCENARIOS, launch, stop_all, wait_exit

SCHEMA_FILE = ROOT / "docs" / "metrics.schema.json"
PAPER = (SCENARIOS / "paper.toml").read_text(encoding="utf-8")

TH, V = 1.2707963267948966, 0.4  # the paper's leader: heading and speed at t = 0


def _on_the_leaders_line(delay_s: float) -> str:
    """An initial state on the leader's straight pre-roll, ``delay_s`` behind it."""
    x, y = 2.3 - V * delay_s * math.cos(TH), -0.3 - V * delay_s * math.sin(TH)
    return f"initial = {{ x_m = {x!r}, y_m = {y!r}, theta_rad = {TH!r}, v_mps = {V!r} }}\n"


PAUSED_LEADER = '\n[[faults]]\ncar = "L"\nkind = "pause"\nat_s = 1.0\nuntil_s = 1.8\n'
BUSY_CHAIN = f"""
[[cars]]
id = "F2"
role = "follower"
follows = "F1"
delay_s = 0.5
{_on_the_leaders_line(1.0)}
[cars.limits]
a_max_mps2 = 3.0

[cars.reconstruction]
capacity = 128

[[links]]
from = "L"
to = "F1"

[links.impairment]
jitter = {{ kind = "uniform", low_s = 0.0, high_s = 0.030 }}
loss = {{ kind = "bernoulli", p = 0.05 }}
duplicate_p = 0.05
reorder = {{ p = 0.05, delay_s = 0.02 }}

[[faults]]
car = "F1"
kind = "pause"
at_s = 4.0
until_s = 4.7

[[faults]]
car = "L"
kind = "pause"
at_s = 7.0
until_s = 7.6

[[faults]]
car = "L"
kind = "pause"
at_s = 9.0
until_s = 10.5
"""


F1_DELAY = "delay_s = 0.5                       # T: tracks p_L(t - T)\n"


def _busy_chain() -> str:
    """paper.toml, its blend at [3, 6] s, F1 on the leader's line, and BUSY_CHAIN."""
    text = PAPER.replace("blend_start_s = 15.0", "blend_start_s = 3.0").replace(
        "blend_end_s = 20.0", "blend_end_s = 6.0").replace(
        F1_DELAY, F1_DELAY + _on_the_leaders_line(0.5))
    assert "blend_start_s = 3.0" in text and "blend_end_s = 6.0" in text
    assert text.count("initial = {") == 1
    return text + BUSY_CHAIN


# ------------------------------------------------------------------------------ the schema
def test_the_committed_schema_is_the_models() -> None:
    assert SCHEMA_FILE.read_text(encoding="utf-8") == metrics_schema_text(), (
        f"{SCHEMA_FILE.relative_to(ROOT)} is out of date: run "
        "`formation metrics schema -o docs/metrics.schema.json`")


def test_the_schema_command_writes_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                      ) -> None:
    assert main(["metrics", "schema", "-o", str(tmp_path / "s.json")]) == 0
    assert json.loads((tmp_path / "s.json").read_text()) == metrics_schema()
    assert main(["metrics", "schema"]) == 0
    assert json.loads(capsys.readouterr().out) == metrics_schema()
    assert metrics_schema()["properties"]["schema_version"]["const"] == SCHEMA_VERSION


def _models(root: type[BaseModel]) -> Iterator[type[BaseModel]]:
    seen: set[type[BaseModel]] = set()
    todo = [root]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        yield m
        for f in m.model_fields.values():
            todo += [t for t in _types(f.annotation) if isinstance(t, type)
                     and issubclass(t, BaseModel)]


def _types(tp: Any) -> Iterator[Any]:
    yield tp
    for a in get_args(tp):
        yield from _types(a)


UNITS = {"_s": "s", "_m": "m", "_mps": "m/s"}


def test_every_field_says_what_it_is_and_its_unit() -> None:
    for model in _models(Metrics):
        assert model.__doc__, model
        for name, f in model.model_fields.items():
            assert f.description, f"{model.__name__}.{name} has no description"
            unit = next((u for suffix, u in UNITS.items() if name.endswith(suffix)), None)
            if unit is not None and name != "schema_version":
                assert f.description.endswith(f", {unit}"), (
                    f"{model.__name__}.{name}: the description must end with its unit "
                    f"', {unit}': {f.description!r}")


# ------------------------------------------------------------------------------ bad files
def _write(path: Path, data: Any) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "metrics.json").write_text(json.dumps(data), encoding="utf-8")
    return path


def test_a_version_1_file_is_refused_naming_the_file_and_both_versions(tmp_path: Path) -> None:
    old = {"schema_version": 1, "eps_s": 2.5, "end_s": 3.0, "chain": ["L"],
           "cars": {"L": {"role": "leader", "t_start_s": 0.0}}, "links": {}}
    run = _write(tmp_path / "old", old)
    with pytest.raises(MetricsFileError) as exc:
        read_metrics(run)
    text = str(exc.value)
    assert str(run / "metrics.json") in text
    assert "schema_version 1" in text and f"reads schema_version {SCHEMA_VERSION}" in text
    assert main(["metrics", "check", str(run)]) == 2
    missing = _write(tmp_path / "none", {"end_s": 1.0})
    with pytest.raises(MetricsFileError, match="schema_version None"):
        read_metrics(missing)


def test_a_bad_field_is_named_with_the_file(valid: dict[str, Any], tmp_path: Path) -> None:
    bad = copy.deepcopy(valid)
    bad["cars"]["F1"]["rms_error_m"] = "small"
    with pytest.raises(MetricsFileError) as exc:
        read_metrics(_write(tmp_path / "a", bad))
    assert "cars.F1.rms_error_m" in str(exc.value) and str(tmp_path / "a") in str(exc.value)
    extra = copy.deepcopy(valid)
    extra["links"]["L->F1"]["tick_period_p50_s"] = 0.001
    with pytest.raises(MetricsFileError, match=r"links\.L->F1\.tick_period_p50_s: Extra"):
        read_metrics(_write(tmp_path / "b", extra))
    gone = copy.deepcopy(valid)
    del gone["recovery"]
    with pytest.raises(MetricsFileError, match="recovery: Field required"):
        read_metrics(_write(tmp_path / "c", gone))
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "metrics.json").write_text("{", encoding="utf-8")
    with pytest.raises(MetricsFileError, match="not JSON"):
        read_metrics(tmp_path / "d")
    assert read_metrics(tmp_path / "nothing") is None
    with pytest.raises(FileNotFoundError):
        load_metrics(tmp_path / "nothing")


def test_an_undefined_number_is_null_never_nan(valid: dict[str, Any]) -> None:
    m = copy.deepcopy(valid)
    m["cars"]["F1"]["rms_error_m"] = float("nan")
    assert Metrics.model_validate(m).cars["F1"].rms_error_m is None
    m["end_s"] = float("inf")  # a required number must be finite
    with pytest.raises(ValueError, match="end_s"):
        Metrics.model_validate(m)


def test_an_old_run_directory_keeps_its_tables_readable(runs: dict[str, Path],
                                                        tmp_path: Path) -> None:
    import shutil

    import formation
    from formation.analysis.plots import plot_run

    old = tmp_path / "old"
    shutil.copytree(runs["paused_chain_inprocess"], old)
    data = read_json(old / "metrics.json")
    data["schema_version"] = 1
    (old / "metrics.json").write_text(json.dumps(data), encoding="utf-8")
    with formation.open_run(old) as run:
        assert run.telemetry("F1").num_rows > 0  # the tables are still there
        assert "metrics.json unreadable" in repr(run) and "schema_version 1" in repr(run)
        with pytest.raises(MetricsFileError, match="schema_version 1"):
            run.metrics  # noqa: B018
    with pytest.raises(MetricsFileError, match=str(old / "metrics.json")):
        plot_run(old)


# ------------------------------------------------------------------------------ real runs
@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("metrics_runs")
    out: dict[str, Path] = {}
    for name, extra, duration in (("paper_real", "", 3.0),
                                  ("paused_leader_real", PAUSED_LEADER, 4.0)):
        scenario = base / f"{name}.toml"
        scenario.write_text(PAPER + extra, encoding="utf-8")
        run = launch(scenario, base / name, "--duration", str(duration), "--quiet")
        try:
            rc = wait_exit(run, 180)
        finally:
            stop_all(run)
        # 5: a paused computer need not be back within 1 mm by the end of a 4 s run
        assert rc in (0, 5), f"{name}: exit {rc}\n{run.stdout()[-2000:]}{run.stderr()[-2000:]}"
        out[name] = base / name
    chain5 = base / "chain5_inprocess"
    assert main(["run", str(SCENARIOS / "chain5.toml"), "--inprocess", "--duration", "4",
                 "--out", str(chain5)]) == 0
    out["chain5_inprocess"] = chain5
    text = _busy_chain()
    parse_scenario(tomllib.loads(text), "busy.toml")  # a valid scenario
    scenario = base / "busy.toml"
    scenario.write_text(text, encoding="utf-8")
    busy = base / "paused_chain_inprocess"
    assert main(["run", str(scenario), "--inprocess", "--duration", "12", "--out",
                 str(busy)]) in (0, 5)
    out["paused_chain_inprocess"] = busy
    return out


@pytest.fixture(scope="module")
def valid(runs: dict[str, Path]) -> dict[str, Any]:
    return read_json(runs["paper_real"] / "metrics.json")


@pytest.mark.integration
def test_real_run_directories_validate_against_the_exported_schema(
    runs: dict[str, Path],
) -> None:
    schema = json.loads(SCHEMA_FILE.read_text(encoding="utf-8"))
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    for name, run in runs.items():
        data = read_json(run / "metrics.json")
        errors = [f"{'.'.join(map(str, e.absolute_path))}: {e.message}"
                  for e in validator.iter_errors(data)]
        assert not errors, f"{name}: {errors[:5]}"
        assert load_metrics(run).schema_version == SCHEMA_VERSION
    kinds = {name: _kind(read_json(run / "metrics.json")) for name, run in runs.items()}
    assert kinds == {"paper_real": "real", "paused_leader_real": "real",
                     "chain5_inprocess": "inprocess", "paused_chain_inprocess": "inprocess"}
    # the schema is not vacuous: what the model refuses, the validator refuses too
    data = read_json(runs["paper_real"] / "metrics.json")
    for path, value in ((("cars", "F1", "rows"), "12"), (("realtime", "cars", "L", "ok"), 2),
                        (("links", "L->F1", "missed"), 0), (("schema_version",), 1),
                        (("run", "mode"), "harness"), (("cars", "L", "role"), "pilot")):
        broken = copy.deepcopy(data)
        node = broken
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        assert not validator.is_valid(broken), path
        with pytest.raises(MetricsFileError):
            parse_metrics(broken)
    for key in ("schema_version", "realtime"):  # every field is written, null or not
        broken = copy.deepcopy(data)
        del broken[key]
        assert not validator.is_valid(broken), key


# ------------------------------------------------------------------------------ no constants
@dataclass(frozen=True)
class Leaf:
    """A numeric field of the model: its path (``*`` for a key, ``[]`` for an item), the model
    that declares it and the roles and kinds of run its ancestors are restricted to."""

    path: str
    model: type[BaseModel]
    name: str
    within: tuple[tuple[str, Any], ...] = ()

    def declared(self, key: str) -> Any:
        own = declared(self.model, self.name, key)
        return own if own is not None else dict(self.within).get(key)


@dataclass(frozen=True)
class Sample:
    run: str
    kind: str
    role: str | None
    value: float | None


def _strip(tp: Any) -> list[Any]:
    """The alternatives of an annotation, None left out."""
    if get_origin(tp) in (Union, types.UnionType):
        return [a for a in get_args(tp) if a is not type(None)]
    return [tp]


def _leaves(model: type[BaseModel], prefix: str = "",
            within: tuple[tuple[str, Any], ...] = ()) -> Iterator[Leaf]:
    for name, f in model.model_fields.items():
        if declared(model, name, "const") is not None:
            continue  # the file's version: one value by definition
        inner = within + tuple((k, v) for k in (ROLES, KINDS)
                               if (v := declared(model, name, k)) is not None)
        for tp in _strip(f.annotation):
            yield from _leaves_of(tp, f"{prefix}{name}", model, name, inner)


def _leaves_of(tp: Any, path: str, owner: type[BaseModel], name: str,
               within: tuple[tuple[str, Any], ...]) -> Iterator[Leaf]:
    origin = get_origin(tp)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        yield from _leaves(tp, path + ".", within)
    elif origin is dict:
        for a in _strip(get_args(tp)[1]):
            yield from _leaves_of(a, path + ".*", owner, name, within)
    elif origin in (list, tuple):
        for a in {a for arg in get_args(tp) for a in _strip(arg)}:
            yield from _leaves_of(a, path + "[]", owner, name, within)
    elif tp in (int, float):
        yield Leaf(path, owner, name, within)
    else:
        assert tp in (bool, str) or get_origin(tp) is Literal, (path, tp)


def _observe(model: type[BaseModel], data: Any, prefix: str, role: str | None,
             roles: dict[str, str], out: dict[str, list[tuple[str | None, Any]]]) -> None:
    """(role, value) of every numeric leaf in ``data``, a ``model``; a null sub-model makes
    every leaf under it null."""
    for name, f in model.model_fields.items():
        _observe_value(f.annotation, None if data is None else data[name], prefix + name, role,
                       roles, out)


def _observe_value(tp: Any, v: Any, path: str, role: str | None, roles: dict[str, str],
                   out: dict[str, list[tuple[str | None, Any]]]) -> None:
    for alt in _strip(tp):
        origin = get_origin(alt)
        if isinstance(alt, type) and issubclass(alt, BaseModel):
            if v is not None and "mode" in alt.model_fields and v.get("mode") != \
                    get_args(alt.model_fields["mode"].annotation)[0]:
                continue  # the other variant of the run info
            _observe(alt, v, path + ".", role, roles, out)
        elif origin is dict:
            for key, item in (v or {}).items():
                keyed_by_car = path.endswith(("cars", "final_reports", "missing_chunks"))
                who = roles.get(key, role) if keyed_by_car else role
                _observe_value(get_args(alt)[1], item, path + ".*", who, roles, out)
        elif origin in (list, tuple):
            item_tp = next(a for arg in get_args(alt) for a in _strip(arg))
            for item in v or []:
                _observe_value(item_tp, item, path + "[]", role, roles, out)
        elif alt in (int, float):
            out[path].append((role, v))


def _kind(data: dict[str, Any]) -> str:
    return data["run"]["mode"] if data["run"]["mode"] == "inprocess" else data["run"]["clock"]


def _samples(runs: dict[str, Path]) -> dict[str, list[Sample]]:
    out: dict[str, list[Sample]] = defaultdict(list)
    for name, run in runs.items():
        data = read_json(run / "metrics.json")
        roles = {cid: c["role"] for cid, c in data["cars"].items()}
        seen: dict[str, list[tuple[str | None, Any]]] = defaultdict(list)
        _observe(Metrics, data, "", None, roles, seen)
        for path, values in seen.items():
            out[path] += [Sample(name, _kind(data), r, v) for r, v in values]
    return out


def _distinct(samples: list[Sample]) -> set[float]:
    return {s.value for s in samples if s.value is not None}


@pytest.mark.integration
def test_no_numeric_field_is_constant_by_construction(runs: dict[str, Path]) -> None:
    """Across the real runs every numeric field takes two values or more (null aside), also
    among the cars of one role and among the deterministic one-process runs (designed to have
    every event: loss, jitter, duplicates, reordering, a pause, saturation, a blend); null only
    where the model says so (``x-roles``, ``x-kinds``). Exceptions are declared in the model: a
    configuration echo (``x-echo``) or an event these runs need not have (``x-event``); an
    event that the one-process runs do vary, for every role, needs no declaration and must
    not have one."""
    leaves = {leaf.path: leaf for leaf in _leaves(Metrics)}
    samples = _samples(runs)
    assert set(samples) - {"schema_version"} <= set(leaves), set(samples) - set(leaves)
    problems: list[str] = []
    for path, leaf in sorted(leaves.items()):
        got = samples.get(path, [])
        only_roles, only_kinds = leaf.declared(ROLES), leaf.declared(KINDS)
        for s in got:
            if only_roles is not None and s.role not in only_roles and s.value is not None:
                problems.append(f"{path}: {s.value} for a {s.role} in {s.run}, but the model "
                                f"says it exists for {only_roles} only")
            if only_kinds is not None and s.kind not in only_kinds and s.value is not None:
                problems.append(f"{path}: {s.value} in {s.run} ({s.kind}), but the model says "
                                f"it exists in {only_kinds} runs only")
        groups: dict[str, list[Sample]] = defaultdict(list)
        for s in got:
            if s.role is not None and (only_roles is None or s.role in only_roles):
                groups[f"every {s.role}"].append(s)
        inproc = [s for s in got if s.kind == "inprocess"]
        if leaf.declared(EVENT):
            by_role: dict[str | None, list[Sample]] = defaultdict(list)
            for s in inproc:
                if s.value is not None:  # the roles (and kinds) it exists for
                    by_role[s.role].append(s)
            if by_role and all(len(_distinct(m)) > 1 for m in by_role.values()):
                problems.append(f"{path}: declared x-event, but the one-process runs vary it "
                                f"({sorted(_distinct(inproc))[:3]}...): drop the declaration")
        if leaf.declared(ECHO) or leaf.declared(EVENT):
            continue
        if len(_distinct(got)) < 2:
            problems.append(f"{path}: {sorted(_distinct(got)) or 'null'} in every run: a "
                            "constant by construction? Remove it, make it true, or declare it "
                            "in the model (x-echo, x-event)")
        if only_kinds is None or "inprocess" in only_kinds:
            groups["every one-process run"] = inproc
        for group, members in groups.items():
            nonnull = [s for s in members if s.value is not None]
            if len(nonnull) >= 2 and len(_distinct(nonnull)) < 2:
                problems.append(f"{path}: {nonnull[0].value} for {group}: constant there")
            if group.split()[1] in ("leader", "follower") and len(members) >= 2 and not nonnull:
                problems.append(f"{path}: null for {group}: declare x-roles in the model")
    assert not problems, "\n".join(problems)


def test_the_declarations_name_what_makes_a_field_vary() -> None:
    for leaf in _leaves(Metrics):
        event = leaf.declared(EVENT)
        assert event is None or (isinstance(event, str) and len(event) > 10), leaf.path
        assert not (leaf.declared(ECHO) and event), f"{leaf.path}: an echo or an event"
    assert declared(CarMetrics, "global_rms_error_m", ROLES) == ["follower"]


def test_sweep_results_take_the_models_fields_a_car_has(runs: dict[str, Path],
                                                         tmp_path: Path) -> None:
    import shutil

    from formation.analysis.metrics_model import CarRealtime, LinkMetrics
    from formation.sweep.results import (
        RESULT_CAR_FIELDS,
        RESULT_LINK_FIELDS,
        RESULT_REALTIME_FIELDS,
        job_row,
    )
    from formation.sweep.spec import Job

    for fields, model in ((RESULT_CAR_FIELDS, CarMetrics), (RESULT_LINK_FIELDS, LinkMetrics),
                          (RESULT_REALTIME_FIELDS, CarRealtime)):
        assert set(fields) <= set(model.model_fields), (model, fields)
        assert not any(declared(model, f, ECHO) for f in fields)  # a result, not an input
    out = tmp_path / "sweep"
    shutil.copytree(runs["paper_real"], out / "runs" / "000")
    row = job_row(None, out, Job(0, "000", {"cars.F1.delay_s": 0.5}, 7))  # type: ignore[arg-type]
    assert row["job"] == "000" and row["seed"] == 7 and row["cars.F1.delay_s"] == 0.5
    m = load_metrics(out / "runs" / "000")
    assert row["cars.F1.global_rms_error_m"] == m.cars["F1"].global_rms_error_m is not None
    assert "cars.L.global_rms_error_m" not in row  # a leader has no global error: no column
    assert row["cars.L.rms_error_m"] == m.cars["L"].rms_error_m
    assert row["realtime.F1.lag_max_s"] == m.realtime.cars["F1"].lag_max_s  # type: ignore[union-attr]
    assert row["links.L->F1.samples"] == m.links["L->F1"].samples
    data = read_json(out / "runs" / "000" / "metrics.json")
    data["schema_version"] = 1
    (out / "runs" / "000" / "metrics.json").write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(MetricsFileError, match=r"runs/000/metrics.json: schema_version 1"):
        job_row(None, out, Job(0, "000", {}, 7))  # type: ignore[arg-type]
