"""The Python API (formation.load_scenario / run / open_run / load_run / open_sweep)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

import formation
from formation.rundir.directory import read_table
from formation.scenario.document import ScenarioError, packaged_scenario

JL = packaged_scenario("jitter_loss")


def test_load_scenario_with_overrides() -> None:
    scn = formation.load_scenario(JL, scenario__duration_s=3.0, cars__F1__delay_s=0.4,
                                  **{"links.0.impairment.loss.p": 0.2})
    assert scn.scenario.duration_s == 3.0
    assert scn.car("F1").delay_s == 0.4
    assert scn.link("L", "F1").impairment.loss.p == 0.2
    assert formation.load_scenario(JL).source == JL.resolve()
    with pytest.raises(ScenarioError, match="cars.F9"):
        formation.load_scenario(JL, cars__F9__delay_s=0.4)
    with pytest.raises(ValueError, match="clock must be one of"):
        formation.run(scn, clock="wall")


def test_run_and_open_run(tmp_path: Path) -> None:
    scn = formation.load_scenario(JL, scenario__duration_s=4.0,
                                  **{"links.0.impairment.loss.p": 0.2})
    result = formation.run(scn, out=tmp_path / "r", plots=False)
    assert result.ok and result.path == tmp_path / "r"
    assert result.metrics is not None and result.metrics.links["L->F1"].lost > 0
    with result.open() as run:
        assert run.cars == ["F1", "L"] and run.links == [("L", "F1")]
        tel = run.telemetry("F1")
        assert isinstance(tel, pa.Table) and tel.num_rows == 4000
        # the same numbers as the file on disk, through Arrow
        np.testing.assert_array_equal(tel["x_m"].to_numpy(),
                                      read_table(tmp_path / "r" / "cars" / "F1.parquet")["x_m"])
        dropped = run.link("L", "F1")["dropped"].to_numpy()
        assert int(dropped.sum()) == result.metrics.links["L->F1"].lost
        assert set(run.tables) == {"cars/F1", "cars/L", "links/L__F1"}
        summary = run.summary().to_pylist()
        assert [r["car"] for r in summary] == ["L", "F1"]
        assert summary[1]["rms_error_m"] == result.metrics.cars["F1"].rms_error_m
        text = repr(run)
        assert "jitter_loss" in text and "F1" in text and "L->F1" in text and "lost" in text
    with pytest.raises(ValueError, match="closed"):
        run.telemetry("F1")
    eager = formation.load_run(tmp_path / "r")
    assert eager.scenario["links"][0]["impairment"]["loss"]["p"] == 0.2
    with pytest.raises(ValueError, match="not a run directory"):
        formation.open_run(tmp_path / "nothing")


def test_open_sweep(tmp_path: Path) -> None:
    from formation.cli.app import main

    out = tmp_path / "sw"
    assert main(["sweep", str(JL), "--set", "cars.F1.delay_s=0.3,0.5", "--duration", "3",
                 "--inprocess", "--quiet", "--out", str(out)]) == 0
    sw = formation.open_sweep(out)
    assert sw.results.num_rows == 2 and "2 runs" in repr(sw)
    job = sw.results.to_pylist()[1]
    assert job["cars.F1.delay_s"] == 0.5
    run = sw.run(job["job"])
    assert json.loads((run.path / "scenario.resolved.json").read_text())["sweep"]["job"] == "001"
    assert run.metrics.cars["F1"].delay_s == 0.5
