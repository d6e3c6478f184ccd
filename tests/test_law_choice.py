"""Choosing a car's law in the scenario (formation/scenario/laws.py, docs/controllers.md).

``[cars.controller] law``: a built-in name, ``"package.module:Class"`` or an entry point of
group ``formation.controllers``. Built-in options are namespaced per law, a user law's are
``[cars.controller.options]`` checked by its own ``Options`` model; a car reads only its own
law's table. Every path that builds a car honours the choice: here the scenario's conversion,
``--set`` and a one-process run (distributed runs and the virtual clock:
tests/test_laws_system.py).
"""

from __future__ import annotations

import json
import textwrap
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agents.car import telemetry_columns
from agents.harness import simulate
from agents.laws.desai import DesaiLaw
from agents.laws.kanayama import KanayamaLaw
from formation.cli.app import main
from formation.rundir.directory import read_table
from formation.scenario.document import ScenarioError, load_scenario, parse_scenario
from formation.scenario.laws import GROUP, entry_point_names
from formation.scenario.overrides import apply_overrides
from tests.helpers.e2e import SCENARIOS

PAPER = (SCENARIOS / "paper.toml").read_text(encoding="utf-8")
F1 = 'delay_s = 0.5                       # T: tracks p_L(t - T)\n'


def _with_f1(lines: str) -> str:
    """paper.toml with ``lines`` (TOML keys) added to F1's [[cars]] entry."""
    assert PAPER.count(F1) == 1
    return PAPER.replace(F1, F1 + lines)


def _problems(text: str) -> list[str]:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(tomllib.loads(text), "s.toml")
    return info.value.problems


def test_one_line_switches_one_cars_law() -> None:
    scn = parse_scenario(tomllib.loads(_with_f1('controller.law = "kanayama"\n')), "s.toml")
    f1, lead = scn.car_config("F1"), scn.car_config("L")
    assert f1.controller.law == "kanayama" and lead.controller.law == "gpi"
    # the GPI gains of [defaults.car.controller] are still there, unused by F1
    assert (f1.controller.zeta_c, f1.controller.wn_c_radps) == (1.0, 2.0)
    assert telemetry_columns(f1)[-4:] == KanayamaLaw.columns
    # and as a table of its own
    text = PAPER + '\n[cars.controller]\nlaw = "desai"\n'  # appended: F1's table
    assert parse_scenario(tomllib.loads(text), "s.toml").car_config("F1").controller.law == \
        "desai"


def test_defaults_hold_several_laws_options_and_a_car_reads_its_own() -> None:
    text = PAPER.replace("[defaults.car.controller]\n", textwrap.dedent("""\
        [defaults.car.controller.kanayama]
        k_x_per_s = 3.0
        [defaults.car.controller.desai]
        d_m = 0.2
        [defaults.car.controller]
        law = "dfl_pd"
        """))
    scn = parse_scenario(tomllib.loads(text), "s.toml")
    lead, f1 = scn.car_config("L"), scn.car_config("F1")
    assert lead.controller.law == f1.controller.law == "dfl_pd"
    assert f1.controller.kanayama.k_x_per_s == 3.0 and f1.controller.desai.d_m == 0.2
    # the other laws' tables are checked even though no car runs them
    bad = PAPER.replace("[defaults.car.controller]\n",
                        "[defaults.car.controller.kanayama]\nk_x_per_s = -1.0\n"
                        "[defaults.car.controller]\n")
    (problem,) = _problems(bad)
    assert problem.startswith("defaults.car.controller.kanayama.k_x_per_s: ")
    assert "greater than 0" in problem


def test_a_bad_law_is_named_with_what_would_do() -> None:
    (p,) = _problems(_with_f1('controller.law = "kanayam"\n'))
    assert p.startswith("cars[1] (F1).controller.law: 'kanayam' is not a built-in law")
    assert "did you mean 'kanayama'?" in p and GROUP in p
    (p,) = _problems(_with_f1('controller.law = "no_such_module_xyz:Law"\n'))
    assert "cannot import 'no_such_module_xyz'" in p and "PYTHONPATH" in p
    (p,) = _problems(_with_f1('controller.law = "json:loads"\n'))
    assert "'json:loads' is a function, not a class" in p
    (p,) = _problems(_with_f1('controller.law = "agents.config:CarConfig"\n'))
    assert "is not an agents.controller.Controller" in p
    # a follower law on the leader
    text = PAPER.replace('role = "leader"                     # required; "leader" | "follower"\n',
                         'role = "leader"\ncontroller.law = "desai"\n')
    (p,) = _problems(text)
    assert p == ("cars[0] (L).controller.law: 'desai' is a follower law; a leader runs one of "
                 "gpi, kanayama, dfl_pd or a user law")
    assert DesaiLaw.roles == ("follower",)


USER_LAW = '''
from pydantic import BaseModel, ConfigDict, Field

from agents.laws.kanayama import KanayamaLaw


class Options(BaseModel):
    model_config = ConfigDict(extra="forbid")
    gain: float = Field(1.0, gt=0)


class Scaled(KanayamaLaw):
    """Kanayama's law with every gain scaled: a user law with options."""
    Options = Options

    def __init__(self, cfg, options):
        super().__init__(cfg)
        self.kx *= options.gain
        self.options = options


class NoOptions(KanayamaLaw):
    def __init__(self, cfg, options):
        assert options is None
        super().__init__(cfg)


class LeaderOnly(NoOptions):
    roles = ("leader",)
'''


@pytest.fixture
def user_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    (tmp_path / "user_laws_t.py").write_text(USER_LAW, encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    return "user_laws_t"


def test_a_user_law_and_its_options(user_module: str) -> None:
    text = _with_f1(f'controller.law = "{user_module}:Scaled"\ncontroller.options.gain = 2.0\n')
    scn = parse_scenario(tomllib.loads(text), "s.toml")
    plugin = scn.car_config("F1").controller.plugin
    assert plugin is not None and plugin.name == f"{user_module}:Scaled"
    assert plugin.options.gain == 2.0
    # the resolved scenario round-trips (options with their defaults filled in)
    resolved = scn.resolved_dict()
    assert resolved["cars"][1]["controller"]["options"] == {"gain": 2.0}
    again = parse_scenario(json.loads(json.dumps(resolved)), "resolved")
    assert again.car_config("F1").controller.plugin == plugin
    cfg = scn.to_sim_config()
    res = simulate(replace(cfg, timing=replace(cfg.timing, duration_s=3.0)))
    assert {"xe_m", "lyapunov_m2"} <= set(res.telemetry["F1"])
    # its options are checked by its own model, the error names the field
    (p,) = _problems(_with_f1(f'controller.law = "{user_module}:Scaled"\n'
                              'controller.options.gain = -1.0\n'))
    assert p.startswith("cars[1] (F1).controller.options.gain: Input should be greater than 0")
    problems = _problems(_with_f1(f'controller.law = "{user_module}:Scaled"\n'
                                  'controller.options = {gian = 1.0, gain = "x"}\n'))
    assert sorted(problems) == [
        "cars[1] (F1).controller.options.gain: Input should be a valid number, unable to parse "
        "string as a number (got 'x')",
        "cars[1] (F1).controller.options.gian: Extra inputs are not permitted"]
    (p,) = _problems(_with_f1(f'controller.law = "{user_module}:NoOptions"\n'
                              'controller.options.gain = 2.0\n'))
    assert p == "cars[1] (F1).controller.options.gain: NoOptions takes no options (it has no " \
        "Options model)"
    (p,) = _problems(_with_f1(f'controller.law = "{user_module}:LeaderOnly"\n'))
    assert "'user_laws_t:LeaderOnly' is a leader law" in p
    # a car running a built-in law leaves a user law's options unused
    text = PAPER.replace("[defaults.car.controller]\n",
                         f'[defaults.car.controller]\nlaw = "{user_module}:Scaled"\n'
                         'options = { gain = 3.0 }\n')
    text = text.replace(F1, F1 + 'controller.law = "kanayama"\n')
    scn = parse_scenario(tomllib.loads(text), "s.toml")
    assert scn.car_config("L").controller.plugin.options.gain == 3.0  # type: ignore[union-attr]
    assert scn.car_config("F1").controller.law == "kanayama"
    assert scn.car_config("F1").controller.plugin is None


def test_an_entry_point_names_a_law(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "ep_laws_t.py").write_text(USER_LAW, encoding="utf-8")
    dist = tmp_path / "ep_laws_t-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ep-laws-t\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[{GROUP}]\nscaled_kanayama = ep_laws_t:Scaled\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "scaled_kanayama" in entry_point_names()
    text = _with_f1('controller.law = "scaled_kanayama"\ncontroller.options.gain = 1.5\n')
    plugin = parse_scenario(tomllib.loads(text), "s.toml").car_config("F1").controller.plugin
    assert plugin is not None and plugin.cls.__name__ == "Scaled" and plugin.options.gain == 1.5
    (p,) = _problems(_with_f1('controller.law = "scaled_kanayma"\n'))
    assert "did you mean 'scaled_kanayama'?" in p and "installed: scaled_kanayama" in p


def test_set_sweeps_the_law_and_a_one_process_run_honours_it(tmp_path: Path) -> None:
    data = tomllib.loads(PAPER)
    for law in ("gpi", "kanayama", "dfl_pd", "desai"):
        over = apply_overrides(data, {"cars.F1.controller.law": law})
        assert parse_scenario(over, "s.toml").car_config("F1").controller.law == law
    scenario = tmp_path / "paper_desai.toml"
    scenario.write_text(_with_f1('controller.law = "desai"\n'), encoding="utf-8")
    assert load_scenario(scenario).car_config("F1").controller.law == "desai"
    out = tmp_path / "run"
    assert main(["run", str(scenario), "--inprocess", "--duration", "8", "--out", str(out),
                 "--quiet"]) == 0
    F = read_table(out / "cars" / "F1.parquet")
    assert {"l_m", "psi_rad"} <= set(F) and "bx_mps2" not in F
    assert np.abs(F["l_m"][F["t_s"] >= 6.0] - 0.3).max() < 0.01  # l -> l_d = d


@pytest.mark.integration
@pytest.mark.slow
def test_a_sweep_over_the_law_and_its_comparison(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from bench.compare_laws import main as compare
    from formation.sweep.results import read_results

    out = tmp_path / "sweep"
    assert main(["sweep", str(SCENARIOS / "jitter_loss.toml"), "--inprocess", "--duration", "4",
                 "--set", "cars.F1.controller.law=gpi,desai", "--set",
                 "links.0.impairment.loss.p=0,0.3", "--out", str(out), "--quiet"]) == 0
    results = read_results(out)
    # the swept string keeps its type beside the metrics (cars.* columns are numbers)
    assert results.column("cars.F1.controller.law").to_pylist() == ["gpi", "gpi", "desai",
                                                                     "desai"]
    capsys.readouterr()
    assert compare([str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("car F1: ") and (out / "compare_laws.md").read_text() in text
    rows = [line for line in text.splitlines() if line.startswith("| loss=")]
    assert [r.split(" | ")[1] for r in rows] == ["gpi", "desai", "gpi", "desai"]
    assert all(r.endswith("| 0/1 | 0/1 |") for r in rows)  # no divergence, all recovered
    assert (out / "figures" / "compare_laws.png").read_bytes()[:4] == b"\x89PNG"
