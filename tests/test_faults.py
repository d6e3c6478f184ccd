"""[[faults]] (formation/faults.py): validation, partitions in one process, and real processes
killed and paused by the launcher (slow, integration)."""

from __future__ import annotations

import csv
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from formation.faults import with_partitions
from formation.inprocess import run_inprocess
from formation.rundir import read_table
from formation.scenario import ScenarioError
from formation.scenario import parse_scenario as _parse
from tests.e2e_util import ROOT, launch, stop_all

PAPER = (ROOT / "scenarios" / "paper.toml").read_text(encoding="utf-8")


def parse_scenario(text: str, source: str):
    return _parse(tomllib.loads(text), source)


def with_faults(text: str, duration_s: float | None = None) -> str:
    out = PAPER
    if duration_s is not None:
        out = out.replace("duration_s = 40.0", f"duration_s = {duration_s}")
    return out + "\n" + text


def test_fault_table_is_validated_with_field_names():
    bad = with_faults('[[faults]]\ncar = "L"\nkind = "pause"\nat_s = 5.0\n'
                      '[[faults]]\ncar = "Lx"\nkind = "kill"\nat_s = 5.0\n')
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(bad, "bad.toml")
    assert "faults[0].until_s: required for kind = 'pause'" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_faults('[[faults]]\ncar = "Lx"\nkind = "kill"\nat_s = 5.0\n'),
                       "bad.toml")
    assert "faults[0].car: no car has id 'Lx' (did you mean 'L'?)" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_faults('[[faults]]\ncar = "L"\nkind = "kill"\nat_s = 5.0\n'
                                   'until_s = 6.0\n'), "bad.toml")
    assert "faults[0].until_s: a kill has no end" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_faults('[[faults]]\ncar = "L"\nkind = "pause"\nat_s = 5.0\n'
                                   'until_s = 9.0\n[[faults]]\ncar = "L"\nkind = "kill"\n'
                                   'at_s = 8.0\n'), "bad.toml")
    assert "faults[1].at_s: overlaps faults[0]" in str(exc.value)


def test_partition_becomes_outages_on_every_link_of_the_car():
    text = with_faults('[[faults]]\ncar = "L"\nkind = "partition"\nat_s = 25.0\n'
                       'until_s = 28.0\n')
    scn = parse_scenario(text, "p.toml")
    imp = scn.link_impairments()[("L", "F1")]
    assert tuple(map(tuple, imp.outages)) == ((25.0, 28.0),)
    # the follower's partition hits the same link (from its receiving side)
    scn2 = parse_scenario(text.replace('car = "L"\nkind = "partition"',
                                       'car = "F1"\nkind = "partition"'), "p.toml")
    assert tuple(map(tuple, scn2.link_impairments()[("L", "F1")].outages)) == ((25.0, 28.0),)
    assert with_partitions({}, scn.faults) == {}


def test_partition_of_the_leader_in_one_process(tmp_path):
    text = with_faults('[[faults]]\ncar = "L"\nkind = "partition"\nat_s = 25.0\n'
                       'until_s = 28.0\n', duration_s=38.0)
    scn = parse_scenario(text, "partition.toml")
    out = run_inprocess(scn, tmp_path / "run", plots=False)
    metrics = json.loads((out / "metrics.json").read_text())
    (r,) = metrics["cars"]["F1"]["recoveries"]
    print(f"\npartition 3 s in one process: {r}")
    assert abs(r["lost_s"] - 24.99) < 1e-9 and abs(r["returned_s"] - 28.0) < 1e-9
    assert r["time_to_1mm_s"] is not None and r["time_to_1mm_s"] <= 10.0
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    assert [(x["car"], x["action"], float(x["t_applied_s"])) for x in rows] == [
        ("L", "partition", 25.0), ("L", "heal", 28.0)]
    tel = read_table(out / "cars" / "F1.parquet")
    assert float(np.min(tel["v_mps"])) >= 0.0


def _distributed(tmp_path: Path, fault: str, duration_s: float) -> tuple[int, Path, str]:
    path = tmp_path / "scenario.toml"
    path.write_text(with_faults(fault, duration_s), encoding="utf-8")
    out = tmp_path / "run"
    run = launch(path, out)
    try:
        rc = run.proc.wait(timeout=duration_s + 240.0)
    finally:
        stop_all(run)
    return rc, out, run.stdout() + run.stderr()


@pytest.mark.slow
@pytest.mark.integration
def test_leader_killed_distributed_follower_comes_to_rest(tmp_path):
    rc, out, text = _distributed(
        tmp_path, '[[faults]]\ncar = "L"\nkind = "kill"\nat_s = 20.0\n', duration_s=30.0)
    assert rc == 0, text[-3000:]
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    (kill,) = [x for x in rows if x["action"] == "kill"]
    assert abs(float(kill["t_applied_s"]) - 20.0) < 0.2 and kill["pid"]
    metrics = json.loads((out / "metrics.json").read_text())
    f1 = metrics["cars"]["F1"]
    (r,) = f1["recoveries"]
    print(f"\nleader killed at 20 s: {r}, final speed {f1['final_speed_mps']}")
    assert r["returned_s"] is None and r["detected_s"] is not None
    tel = read_table(out / "cars" / "F1.parquet")
    assert float(np.min(tel["v_mps"])) >= 0.0  # no reversal
    assert f1["final_speed_mps"] <= 0.05


@pytest.mark.slow
@pytest.mark.integration
def test_leader_paused_3s_distributed(tmp_path):
    rc, out, text = _distributed(
        tmp_path, '[[faults]]\ncar = "L"\nkind = "pause"\nat_s = 20.0\nuntil_s = 23.0\n',
        duration_s=36.0)
    assert rc == 0, text[-3000:]
    rows = list(csv.DictReader(open(out / "faults.csv", encoding="utf-8")))
    assert [x["action"] for x in rows] == ["stop", "cont"]
    metrics = json.loads((out / "metrics.json").read_text())
    f1 = metrics["cars"]["F1"]
    print(f"\nleader paused 3 s: {f1['recoveries']}")
    (r,) = [x for x in f1["recoveries"] if abs(x["lost_s"] - 20.0) < 0.2]
    assert r["returned_s"] is not None and r["time_to_1mm_s"] is not None
    assert r["time_to_1mm_s"] <= 10.0
    tel = read_table(out / "cars" / "F1.parquet")
    assert float(np.min(tel["v_mps"])) >= 0.0
