"""Sweeps: dotted-path overrides, validation before anything runs, the 2 x 2 jitter x loss sweep
(one process, --jobs 2), resuming, results table and figures."""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

import duckdb
import pandas as pd
import polars as pl
import pyarrow.parquet as pq
import pytest

from formation.cli.app import main
from formation.scenario import overrides as ov
from formation.scenario.document import ScenarioError, packaged_scenario
from formation.scenario.toml_out import dumps_toml
from tests.helpers.e2e import ROOT

JL = packaged_scenario("jitter_loss")
JIT = "links.0.impairment.jitter.high_s"
LOSS = "links.0.impairment.loss.p"


# ------------------------------------------------------------------------------ overrides
def test_parse_set_values_and_errors() -> None:
    assert ov.parse_set(f"{JIT}=0,0.04") == (JIT, [0, 0.04])
    assert ov.parse_set("links.0.impairment.jitter.kind=uniform,'normal'") == (
        "links.0.impairment.jitter.kind", ["uniform", "normal"])
    assert ov.parse_set("x.outages=[[1, 2]],[]") == ("x.outages", [[[1, 2]], []])
    for bad, what in (("nopath", "expected PATH="), ("a..b=1", "empty segment"),
                      ("a=1,1", "repeated"), ("a=[1,", "not a TOML value")):
        with pytest.raises(ov.OverrideError, match=what):
            ov.parse_set(bad)


def test_apply_by_index_and_by_car_id() -> None:
    base = ov.read_toml(JL)
    new = ov.apply_overrides(base, {LOSS: 0.2, "cars.F1.delay_s": 0.3,
                                    "cars.F1.limits.v_max_mps": 3.0})
    assert new["links"][0]["impairment"]["loss"]["p"] == 0.2
    f1 = next(c for c in new["cars"] if c["id"] == "F1")
    assert f1["delay_s"] == 0.3 and f1["limits"] == {"v_max_mps": 3.0}
    assert base["links"][0]["impairment"]["loss"]["p"] == 0.05  # the input is not changed
    for path, what in (("links.1.seed", "links has 1 entries"),
                       ("cars.F7.delay_s", "no entry with id 'F7'"),
                       ("links.first.seed", "choose an entry by index"),
                       ("scenario.name.x", "is a value")):
        with pytest.raises(ov.OverrideError, match=what):
            ov.apply_overrides(base, {path: 1})


def test_toml_writer_round_trips_every_shipped_scenario() -> None:
    for f in sorted(packaged_scenario("paper").parent.glob("*.toml")):
        data = ov.read_toml(f)
        assert tomllib.loads(dumps_toml(data, ["header"])) == data, f.name


def test_scenario_with_validates_the_result() -> None:
    scn, _ = ov.scenario_with(JL, {LOSS: 0.1})
    assert scn.link("L", "F1").impairment.loss.p == 0.1
    with pytest.raises(ScenarioError, match="did you mean 'delay_s'"):
        ov.scenario_with(JL, {"cars.F1.dely_s": 0.3})


# ------------------------------------------------------------------------------ validation
def test_bad_path_or_value_exits_2_before_anything_runs(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "sw"
    rc = main(["sweep", str(JL), "--set", f"{LOSS}=0,0.05", "--set", "links.4.seed=1,2",
               "--inprocess", "--out", str(out)])
    assert rc == 2 and not out.exists()
    assert "links.4.seed" in capsys.readouterr().err
    rc = main(["sweep", str(JL), "--set", f"{LOSS}=0,1.5", "--inprocess", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert "loss" in err and "1.5" in err  # the job, the field and the bad value named
    assert main(["sweep", str(JL), "--inprocess", "--out", str(out)]) == 2  # nothing to sweep
    assert main(["sweep", str(JL), "--set", f"{LOSS}=0", "--seeds", "0", "--out",
                 str(out)]) == 2
    assert not out.exists()


# ------------------------------------------------------------------------------ the 2 x 2 sweep
def test_two_by_two_jitter_loss_sweep(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "sw"
    args = ["sweep", str(JL), "--set", f"{JIT}=0,0.04", "--set", f"{LOSS}=0,0.05",
            "--duration", "8", "--inprocess", "--jobs", "2", "--out", str(out)]
    assert main(args) == 0, capsys.readouterr()
    table = pq.read_table(out / "results.parquet")
    rows = table.to_pylist()
    assert table.num_rows == 4
    assert {(r[JIT], r[LOSS]) for r in rows} == {(0, 0), (0, 0.05), (0.04, 0), (0.04, 0.05)}
    assert all(r["exit_code"] == 0 and r["seed"] == 0 for r in rows)
    for r in rows:  # error columns for both cars, from true positions
        for car in ("L", "F1"):
            assert math.isfinite(r[f"cars.{car}.rms_error_m"]), (car, r)
        # the link's own ground truth follows the swept values
        assert (r["links.L->F1.loss_ratio"] > 0.01) == (r[LOSS] > 0), r
        assert (r["links.L->F1.latency_p99_s"] > 0.02) == (r[JIT] > 0), r
        assert r["links.L->F1.latency_p99_s"] <= 0.04 + 1e-9
    # plain Parquet, the parameters as columns: every tool reads it; the documented query runs
    assert list(pd.read_parquet(out / "results.parquet")[LOSS]) == [0, 0.05, 0, 0.05]
    assert pl.read_parquet(out / "results.parquet")["job"].to_list() == [
        "000", "001", "002", "003"]
    block = re.search(r"<!-- reading:sweep -->\n```python\n(.*?)^```",
                      (ROOT / "docs" / "scenarios.md").read_text(), re.S | re.M)
    assert block is not None
    by_point = eval(block.group(1), {"duckdb": duckdb, "sweep": str(out)})  # noqa: S307
    assert [(loss, jit, n) for loss, jit, _, n in by_point] == [
        (0, 0, 1), (0, 0.04, 1), (0.05, 0, 1), (0.05, 0.04, 1)]
    assert {f1 for *_, f1, _ in by_point} == {r["cars.F1.rms_error_m"] for r in rows}
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 5 and csv_lines[0].split(",") == table.column_names
    # each job: an ordinary run directory with its overrides recorded
    resolved = json.loads((out / "runs" / "003" / "scenario.resolved.json").read_text())
    assert resolved["sweep"]["overrides"] == {JIT: 0.04, LOSS: 0.05, "scenario.seed": 0}
    assert resolved["links"][0]["impairment"]["loss"]["p"] == 0.05
    assert (out / "runs" / "003" / "cars" / "F1.parquet").is_file()
    # --jobs 2: two job processes ran at the same time
    spans = [(j["started_unix_s"], j["started_unix_s"] + j["wall_s"]) for j in
             (json.loads((out / "runs" / n / "job.json").read_text()) for n in
              ("000", "001", "002", "003"))]
    assert any(a0 < b1 and b0 < a1 for i, (a0, a1) in enumerate(spans)
               for (b0, b1) in spans[i + 1:])
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert figs == sorted([f"{JIT.replace('.', '_')}.png", f"{LOSS.replace('.', '_')}.png",
                           "heatmap.png"])
    assert all((out / "figures" / f).stat().st_size > 10_000 for f in figs)
    # resumable: the same call again runs nothing
    capsys.readouterr()
    mtimes = {n: (out / "runs" / n / "job.json").stat().st_mtime_ns for n in ("000", "003")}
    assert main(args) == 0
    assert "4 already done" in capsys.readouterr().out
    assert mtimes == {n: (out / "runs" / n / "job.json").stat().st_mtime_ns for n in mtimes}
    # a different sweep into the same directory is refused
    assert main([*args[:-2], "--seeds", "2", "--out", str(out)]) == 2
    # --plot redraws from the results alone
    (out / "figures" / "heatmap.png").unlink()
    assert main(["sweep", "--plot", str(out)]) == 0
    assert (out / "figures" / "heatmap.png").is_file()


def test_sweep_figures_show_the_worst_cars_in_chain_order() -> None:
    from formation.sweep.plots import MAIN_METRIC, worst_cars

    cars = [f"F{i}" for i in range(1, 9)]
    err = {"F1": 1e-5, "F2": 3e-3, "F3": 2e-5, "F4": 5e-2, "F5": 1e-4, "F6": 9e-3,
           "F7": 4e-5, "F8": 1e-3}
    rows = [{f"cars.{c}.{MAIN_METRIC}": e for c, e in err.items()},
            {f"cars.{c}.{MAIN_METRIC}": e / 10 for c, e in err.items()}]
    rows[1]["cars.F1.rms_error_m"] = None  # F1 diverged in one job: counts as the worst
    assert worst_cars(rows, cars, 4) == ["F1", "F2", "F4", "F6"]
    assert worst_cars(rows, cars, 20) == cars
