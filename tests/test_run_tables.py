"""Every table of real run directories, read with pandas, polars and DuckDB: exact values, the
declared names and dtypes, and a ``meta.json`` that describes them.

- chain5 in one process and a faults run (a partition and a pause) in one process: what each
  tool reads equals ``agents.harness.simulate``'s own arrays for the same configuration, bit
  for bit (the error columns: the project's error series of those arrays);
- the paper pair distributed on the virtual clock (one process per car and the recorder, on
  Zenoh): what each tool reads equals the harness's arrays, bit for bit;
- the paper pair distributed on the real clock (recorder part files merged in chunk order):
  what each tool reads equals the project's own reader, bit for bit, for the telemetry, link
  and loop-timing tables.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import duckdb
import jsonschema
import numpy as np
import pandas as pd
import polars as pl
import pytest

from agents.config import with_duration
from agents.harness import SimResult, simulate
from agents.laws import law_schema
from formation.analysis.chain_metrics import cut_at_divergence
from formation.analysis.error_series import with_error_columns
from formation.analysis.metrics import error_series
from formation.analysis.metrics_model import SCHEMA_VERSION
from formation.cli.app import main
from formation.launch.inprocess import build_links
from formation.rundir import directory as rd
from formation.rundir.export import export_csv
from formation.rundir.meta import META_VERSION, UNDECLARED, meta_schema_text, read_meta
from formation.rundir.tables import TABLE_KINDS, table_kind
from formation.scenario.document import load_scenario
from formation.scenario.faults import computer_faults
from formation.version import VERSION
from linklog.column import Column
from tests.helpers.e2e import ROOT, SCENARIOS, launch, stop_all, wait_exit

TOOLS = ("pandas", "polars", "duckdb")
META_SCHEMA = ROOT / "docs" / "meta.schema.json"
FAULTS = """
[[faults]]
car = "L"
kind = "partition"
at_s = 8.0
until_s = 9.0

[[faults]]
car = "F1"
kind = "pause"
at_s = 12.0
until_s = 12.5
"""


def _bits(a: object) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64).tobytes()


def read_with(tool: str, path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(columns, dtype names) of one Parquet file as `tool` reads it, nothing of this project's
    in between."""
    if tool == "pandas":
        df = pd.read_parquet(path)
        return ({c: df[c].to_numpy() for c in df.columns},
                {c: str(df[c].dtype) for c in df.columns})
    if tool == "polars":
        pf = pl.read_parquet(path)
        return ({c: pf[c].to_numpy() for c in pf.columns},
                {c: str(pf.schema[c]).lower() for c in pf.columns})
    rel = duckdb.sql("SELECT * FROM read_parquet(?)", params=[str(path)])
    cols = rel.fetchnumpy()
    return ({c: np.asarray(cols[c]) for c in rel.columns},
            {c: str(np.asarray(cols[c]).dtype) for c in rel.columns})


def assert_tools_read(path: Path, expected: dict[str, np.ndarray]) -> None:
    """Every tool reads `path` with `expected`'s columns in order, each column's declared dtype
    and `expected`'s values bit for bit."""
    kind = table_kind(path.parent.name)
    for tool in TOOLS:
        cols, dtypes = read_with(tool, path)
        assert list(cols) == list(expected), (tool, path)
        for name, want in expected.items():
            declared = kind.column(name)
            assert declared is not None, (path, name)
            assert dtypes[name] == declared.dtype, (tool, path, name, dtypes[name])
            assert _bits(cols[name]) == _bits(want), (tool, path, name)


def assert_meta_describes(run_dir: Path) -> None:
    """meta.json validates against docs/meta.schema.json and says what the files hold."""
    doc = json.loads((run_dir / rd.META_FILE).read_text())
    jsonschema.validate(doc, json.loads(META_SCHEMA.read_text()))
    meta = read_meta(rd.RunDirectory.open(run_dir))
    assert meta is not None
    assert meta.meta_version == META_VERSION and meta.formation_version == VERSION
    assert meta.metrics_schema_version == SCHEMA_VERSION
    assert [t.directory for t in meta.tables] == [k.directory for k in TABLE_KINDS]
    listed = {f.path for t in meta.tables for f in t.files}
    on_disk = {p.relative_to(run_dir).as_posix() for p in run_dir.glob("*/*.parquet")}
    assert listed == on_disk
    for t in meta.tables:
        kind = table_kind(t.directory)
        assert [(c.name, c.dtype, c.unit) for c in t.columns] == [
            (c.name, c.dtype, c.unit) for c in kind.columns]
        assert all(c.meaning and c.meaning != UNDECLARED for c in t.columns)
        for f in t.files:
            df = pd.read_parquet(run_dir / f.path)
            assert len(df) == f.rows > 0, f.path
            assert list(df.columns) == [c.name for c in t.columns if c.name not in f.lacks]


def _inprocess(tmp_path: Path, scenario: Path, duration_s: float) -> tuple[Path, SimResult]:
    out = tmp_path / "run"
    assert main(["run", str(scenario), "--inprocess", "--duration", str(duration_s),
                 "--out", str(out), "--quiet"]) == 0
    scn = load_scenario(scenario)
    cfg = with_duration(scn.to_sim_config(), duration_s)
    return out, simulate(cfg, build_links(scn), computer_faults(scn.faults))


def _assert_equals_harness(out: Path, result: SimResult) -> None:
    cars = result.config.cars
    series = cut_at_divergence(error_series(result.telemetry, cars), result.telemetry)
    assert sorted(p.stem for p in (out / "cars").glob("*.parquet")) == sorted(result.telemetry)
    for cid, table in result.telemetry.items():
        expected = with_error_columns(table, series[cid])
        assert_tools_read(out / "cars" / f"{cid}.parquet", expected)
    assert len(result.links) == len(list((out / "links").glob("*.parquet")))
    for (src, dst), table in result.links.items():
        assert_tools_read(out / "links" / f"{src}__{dst}.parquet", dict(table))
    assert_meta_describes(out)


@pytest.mark.slow
def test_chain5_in_one_process_every_tool_reads_the_harness_arrays(tmp_path: Path) -> None:
    out, result = _inprocess(tmp_path, SCENARIOS / "chain5.toml", 4.0)
    assert len(result.telemetry) == 6
    _assert_equals_harness(out, result)


@pytest.mark.slow
def test_a_faults_run_every_tool_reads_the_harness_arrays(tmp_path: Path) -> None:
    scenario = tmp_path / "faults.toml"
    scenario.write_text((SCENARIOS / "paper.toml").read_text() + FAULTS)
    out, result = _inprocess(tmp_path, scenario, 20.0)
    link = result.links[("L", "F1")]
    assert link["dropped"].sum() > 50  # the partition dropped a second of samples
    assert (out / "faults.csv").is_file()
    _assert_equals_harness(out, result)
    # DuckDB over the tables, as docs/run-directory.md shows it
    lost = duckdb.sql("SELECT count(*) FROM read_parquet(?) WHERE dropped = 1",
                      params=[str(out / "links" / "L__F1.parquet")]).fetchall()[0]
    assert lost is not None and lost[0] == int(link["dropped"].sum())


@pytest.mark.integration
def test_the_paper_pair_distributed_every_tool_reads_what_the_project_reads(
        tmp_path: Path) -> None:
    out = tmp_path / "run"
    run = launch(SCENARIOS / "paper.toml", out, "--duration", "3", "--quiet")
    try:
        assert wait_exit(run, 120) == 0, run.stderr()
    finally:
        stop_all(run)
    tables = rd.RunDirectory.open(out).table_paths()
    assert {p.parent.name for p in tables} == {"cars", "links", "timing"}
    assert not list(out.rglob("*.parts"))  # the recorder merged every part
    for path in tables:
        ours = rd.read_table(path)
        assert len(ours["t_s" if "t_s" in ours else "seq"]) > 1000 or path.parent.name == "links"
        assert_tools_read(path, ours)
    tel = rd.read_table(out / "cars" / "F1.parquet")
    assert np.all(np.diff(tel["t_s"]) > 0)  # chunks merged in order
    assert_meta_describes(out)


@pytest.mark.integration
@pytest.mark.slow
def test_the_paper_pair_distributed_on_the_virtual_clock_every_tool_reads_the_harness_arrays(
        tmp_path: Path) -> None:
    """One process per car and the recorder on Zenoh, on the virtual clock (deterministic: the
    same run as the harness's): what each tool reads is the harness's arrays, bit for bit."""
    out = tmp_path / "run"
    run = launch(SCENARIOS / "paper.toml", out, "--clock", "virtual", "--duration", "3",
                 "--quiet")
    try:
        assert wait_exit(run, 180) == 0, run.stderr()
    finally:
        stop_all(run)
    assert json.loads((out / "metrics.json").read_text())["run"]["mode"] == "distributed"
    scn = load_scenario(SCENARIOS / "paper.toml")
    result = simulate(with_duration(scn.to_sim_config(), 3.0), build_links(scn))
    _assert_equals_harness(out, result)


@pytest.mark.parametrize("law", ["kanayama", "desai"])
def test_another_laws_columns_are_described_in_meta(tmp_path: Path, law: str) -> None:
    """A built-in law other than GPI: its own columns in the files carry its declared unit and
    meaning, and meta.json lists them so; the GPI laws' columns are what those files lack."""
    from formation.scenario.overrides import apply_overrides, read_toml
    from formation.scenario.toml_out import dumps_toml

    scenario = tmp_path / "law.toml"
    doc = apply_overrides(read_toml(SCENARIOS / "paper.toml"),
                          {"cars.F1.controller.law": law})
    scenario.write_text(dumps_toml(doc, [f"paper.toml, F1 on the {law} law"]))
    out = tmp_path / "run"
    assert main(["run", str(scenario), "--inprocess", "--duration", "2", "--out", str(out),
                 "--quiet"]) == 0
    own = {c.name: c for c in law_schema(load_scenario(scenario).to_sim_config().cars[1])}
    assert own and all(isinstance(c, Column) for c in own.values())
    meta = read_meta(rd.RunDirectory.open(out))
    assert meta is not None
    cars = next(t for t in meta.tables if t.directory == "cars")
    listed = {c.name: c for c in cars.columns}
    for name, c in own.items():
        assert (listed[name].unit, listed[name].meaning) == (c.unit, c.meaning)
        field = rd.read_arrow(out / "cars" / "F1.parquet").schema.field(name)
        assert field.metadata == {b"unit": c.unit.encode(), b"meaning": c.meaning.encode()}
    f1 = next(f for f in cars.files if f.path == "cars/F1.parquet")
    assert {"bx_mps2", "by_mps2"} <= set(f1.lacks)
    assert not set(own) & set(f1.lacks)


def _size_ratio(out: Path) -> float:
    """The run's tables against the same tables as CSV (``formation export --csv``)."""
    parquet = sum(p.stat().st_size for p in rd.RunDirectory.open(out).table_paths())
    with tempfile.TemporaryDirectory() as tmp:
        csv = sum(p.stat().st_size for p in export_csv(out, tmp))
    return parquet / csv


@pytest.mark.slow
def test_chain20_in_one_process_tables_are_at_most_035_of_their_csv(tmp_path: Path) -> None:
    """The 21-car chain in one process (a short run; the full 40 s figure, 0.274, is in
    docs/benchmarks.md: ``python -m bench.rundir_sizes``)."""
    out = tmp_path / "run"
    assert main(["run", str(SCENARIOS / "chain20.toml"), "--inprocess", "--duration", "6",
                 "--out", str(out), "--quiet"]) == 0
    ratio = _size_ratio(out)
    print(f"chain20 in one process, 6 s: tables / CSV = {ratio:.3f}")
    assert ratio <= 0.35, ratio


@pytest.mark.integration
@pytest.mark.slow
def test_the_paper_pair_distributed_tables_are_at_most_035_of_their_csv(tmp_path: Path) -> None:
    """The paper pair, one process per car in real time, with its loop-timing tables (a short
    run; the full 40 s figure, 0.247, is in docs/benchmarks.md)."""
    out = tmp_path / "run"
    run = launch(SCENARIOS / "paper.toml", out, "--duration", "6", "--quiet")
    try:
        assert wait_exit(run, 120) == 0, run.stderr()
    finally:
        stop_all(run)
    assert (out / "timing" / "F1.parquet").is_file()
    ratio = _size_ratio(out)
    print(f"paper pair distributed, 6 s: tables / CSV = {ratio:.3f}")
    assert ratio <= 0.35, ratio


def test_meta_schema_file_is_current() -> None:
    assert META_SCHEMA.read_text(encoding="utf-8") == meta_schema_text(), (
        "docs/meta.schema.json is stale: run `python -m formation.rundir.meta -o "
        "docs/meta.schema.json`")


def test_declared_integer_columns_refuse_what_they_cannot_hold(tmp_path: Path) -> None:
    run = rd.RunDirectory(tmp_path / "r")
    link = {c: np.arange(4.0) for c in rd.LINK_COLUMNS}
    link["dropped"] = np.array([0.0, 1.0, np.nan, 0.0])
    with pytest.raises(ValueError, match=r"'dropped' is declared int64 but row 2 holds nan"):
        run.write_link("a", "b", link)
    assert not run.link_path("a", "b").exists()
    w = run.timing_writer("a", flush_every=1)
    w.append_rows(np.zeros((2, len(rd.TIMING_COLUMNS))))
    bad = np.zeros((3, len(rd.TIMING_COLUMNS)))
    bad[1, rd.TIMING_COLUMNS.index("skipped")] = 0.5
    with pytest.raises(ValueError, match="'skipped'"):
        w.append_rows(bad)
    w.close()
    assert len(rd.read_table(run.timing_path("a"))["tick"]) == 2  # the good rows, nothing else
    field = rd.read_arrow(run.timing_path("a")).schema.field("lateness_s")
    assert field.metadata == {b"unit": b"s", b"meaning": table_kind("timing").column(
        "lateness_s").meaning.encode()}  # type: ignore[union-attr]
