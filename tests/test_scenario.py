"""Scenario files: every shipped file loads and converts; bad files give located errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from agents import config as ac
from agents.gains import controller_gains, observer_gains
from bus.impairment import ImpairmentConfig
from formation.scenario.document import (
    DEFAULT_SCENARIO,
    SCENARIO_DIR,
    Scenario,
    ScenarioError,
    json_schema,
    load_scenario,
    packaged_scenario,
    parse_scenario,
)

SHIPPED = sorted(SCENARIO_DIR.glob("*.toml"))

LEADER = """
[[cars]]
id = "L"
role = "leader"
initial = { x_m = 2.3, y_m = -0.3, theta_rad = 1.2707963267948966, v_mps = 0.4 }
"""

PAIR = '[scenario]\nname = "t"\n' + LEADER + """
[[cars]]
id = "F1"
role = "follower"
follows = "L"
"""


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _errors(tmp_path: Path, text: str) -> tuple[Path, list[str]]:
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    lines = str(info.value).splitlines()
    assert lines, "a ScenarioError must carry at least one problem"
    for line in lines:
        assert line.startswith(f"{path}: "), line  # every line names the file
    assert len(lines) == len(info.value.problems)
    return path, [line.removeprefix(f"{path}: ") for line in lines]


# --------------------------------------------------------------------------- shipped files
def test_the_shipped_scenarios_are_there() -> None:
    names = {p.stem for p in SHIPPED}
    assert {"paper", "chain3", "chain5", "jitter_loss", "two_followers"} <= names
    assert DEFAULT_SCENARIO == SCENARIO_DIR / "paper.toml"
    assert packaged_scenario("chain5") == SCENARIO_DIR / "chain5.toml"
    with pytest.raises(ValueError, match="no shipped scenario"):
        packaged_scenario("nope")


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_scenario_loads_converts_and_round_trips(path: Path) -> None:
    scn = load_scenario(path)
    assert scn.source == path.resolve()
    assert scn.name == path.stem
    sim = scn.to_sim_config()
    assert isinstance(sim, ac.SimConfig)
    assert [c.car_id for c in sim.cars] == list(scn.car_ids)
    assert sum(c.role == "leader" for c in sim.cars) == 1
    for car in sim.cars:
        assert car.initial is not None  # offset rule resolved
        assert all(math.isfinite(v) for v in (car.initial.x_m, car.initial.y_m,
                                               car.initial.theta_rad, car.initial.v_mps))
    # The resolved dict is JSON and is itself a valid scenario giving the same SimConfig.
    resolved = json.loads(json.dumps(scn.resolved_dict()))
    again = parse_scenario(resolved, "resolved")
    assert again.to_sim_config() == sim
    assert again.resolved_dict() == resolved
    # every car's seed is distinct by default, every follower has an impairment entry
    assert len({c.seed for c in sim.cars}) == len(sim.cars)
    pairs = {(c.follows, c.car_id) for c in sim.cars if c.follows}
    assert set(scn.link_impairments()) == pairs
    assert set(scn.link_seeds()) == pairs
    assert len(set(scn.link_seeds().values())) == len(pairs)


def test_paper_scenario_resolves_to_the_design_notes_values() -> None:
    scn = load_scenario(DEFAULT_SCENARIO)
    sim = scn.to_sim_config()
    assert sim.timing == ac.TimingConfig(duration_s=40.0, control_rate_hz=1000.0,
                                         publish_rate_hz=100.0, rk4_substeps=1, preroll_s=None)
    assert sim.reference.kind == "paper_blend"
    params = dict(sim.reference.params)
    assert params == {"omega_radps": 0.5, "a_start_m": 2.0, "b_start_m": 1.0, "a_end_m": 4.0,
                      "b_end_m": 4.0, "blend_start_s": 15.0, "blend_end_s": 20.0}
    leader, follower = sim.cars
    assert (leader.car_id, leader.role, leader.follows) == ("L", "leader", None)
    assert (follower.car_id, follower.role, follower.follows) == ("F1", "follower", "L")
    assert leader.initial == ac.InitialState(2.3, -0.3, math.pi / 2 - 0.3, 0.4)
    assert follower.delay_s == 0.5
    for car in sim.cars:
        # (s + 20)^5 = s^5 + 100 s^4 + 4000 s^3 + 8e4 s^2 + 8e5 s + 3.2e6
        np.testing.assert_allclose(observer_gains(car.observer),
                                   [3.2e6, 8e5, 8e4, 4000.0, 100.0], rtol=1e-12)
        assert controller_gains(car.controller) == pytest.approx((4.0, 4.0))
        assert car.clutch_eps_s == 2.5
        assert car.leader == ac.LeaderOptions()
        assert car.follower == ac.FollowerOptions()
        assert car.sensor_noise_std_m == 0.0
    # Offset rule: p_L(-T) on the leader's straight pre-roll + (0.3, -0.3), heading - 0.3.
    th = math.pi / 2 - 0.3
    expect = (2.3 - 0.5 * 0.4 * math.cos(th) + 0.3, -0.3 - 0.5 * 0.4 * math.sin(th) - 0.3,
              th - 0.3, 0.32)
    got = follower.initial
    assert got is not None
    assert (got.x_m, got.y_m, got.theta_rad, got.v_mps) == pytest.approx(expect, abs=1e-12)
    assert (round(got.x_m, 3), round(got.y_m, 3), round(got.theta_rad, 3), got.v_mps) == (
        2.541, -0.791, 0.971, 0.32)
    assert scn.link("L", "F1") is None
    assert scn.link_impairments()[("L", "F1")].is_ideal


def test_chain5_uses_the_robust_options_and_alternating_offsets() -> None:
    scn = load_scenario(SCENARIO_DIR / "chain5.toml")
    sim = scn.to_sim_config()
    assert [c.car_id for c in sim.cars] == ["L", "F1", "F2", "F3", "F4", "F5"]
    assert [c.follows for c in sim.cars] == [None, "L", "F1", "F2", "F3", "F4"]
    assert [scn.depth(i) for i in scn.car_ids] == [0, 1, 2, 3, 4, 5]
    by_id = {c.car_id: c for c in sim.cars}
    for c in sim.cars[1:]:
        assert c.follower.m_from == "unclutched"
        assert c.limits.v_min_mps == 0.0
        assert c.delay_s == 0.5
        pred = by_id[c.follows].initial
        # heading offset alternates: - 0.3 for odd k, + 0.3 for even k
        k = scn.depth(c.car_id)
        assert c.initial.theta_rad - pred.theta_rad == pytest.approx(-0.3 if k % 2 else 0.3)


def test_jitter_loss_impairs_only_the_follower_link() -> None:
    scn = load_scenario(SCENARIO_DIR / "jitter_loss.toml")
    imp = scn.link_impairments()[("L", "F1")]
    assert isinstance(imp, ImpairmentConfig)
    assert imp.jitter.kind == "uniform"
    assert (imp.jitter.low_s, imp.jitter.high_s) == (0.0, 0.04)
    assert imp.loss.kind == "bernoulli" and imp.loss.p == 0.05
    assert not imp.is_ideal
    paper = load_scenario(DEFAULT_SCENARIO).to_sim_config()
    # Same cars and timing as the paper scenario; only the link differs.
    assert scn.to_sim_config().cars == paper.cars
    assert "1 impaired link" in scn.summary()


def test_two_followers_of_one_leader() -> None:
    scn = load_scenario(SCENARIO_DIR / "two_followers.toml")
    sim = scn.to_sim_config()
    followers = [c for c in sim.cars if c.role == "follower"]
    assert [c.follows for c in followers] == ["L", "L"]
    assert followers[0].delay_s != followers[1].delay_s
    assert followers[0].initial != followers[1].initial


# --------------------------------------------------------------------------- behaviour
def test_defaults_apply_to_every_car_and_a_cars_own_value_wins(tmp_path: Path) -> None:
    text = '[scenario]\nname = "t"\n[defaults.car]\ndelay_s = 0.7\nsensor_noise_std_m = 0.001\n'
    text += '[defaults.car.observer]\nwn_radps = 10.0\np_radps = 5.0\n' + LEADER
    text += '[[cars]]\nid = "F1"\nrole = "follower"\nfollows = "L"\ndelay_s = 0.3\n'
    text += '[cars.observer]\nwn_radps = 12.0\n'
    sim = load_scenario(_write(tmp_path, text)).to_sim_config()
    leader, f1 = sim.cars
    assert leader.delay_s == 0.7 and f1.delay_s == 0.3
    assert leader.sensor_noise_std_m == f1.sensor_noise_std_m == 0.001
    assert (leader.observer.wn_radps, leader.observer.p_radps) == (10.0, 5.0)
    assert (f1.observer.wn_radps, f1.observer.p_radps) == (12.0, 5.0)  # merged key by key


def test_explicit_poles_and_clock_and_link_seed(tmp_path: Path) -> None:
    text = PAIR + "poles = [-20, -20, -20, [-15, 5], [-15, -5]]\n"
    text = text.replace('follows = "L"\n', 'follows = "L"\n[cars.observer]\n')
    text += '[cars.clock]\noffset_s = 0.005\ndrift_ppm = 20.0\n'
    text += '[[links]]\nfrom = "L"\nto = "F1"\nseed = 42\n'
    scn = load_scenario(_write(tmp_path, text))
    f1 = scn.to_sim_config().cars[1]
    assert f1.observer.poles == (-20, -20, -20, complex(-15, 5), complex(-15, -5))
    poly = np.poly(np.array(f1.observer.poles))
    np.testing.assert_allclose(observer_gains(f1.observer), poly[1:][::-1].real)
    assert (scn.car("F1").clock.offset_s, scn.car("F1").clock.drift_ppm) == (0.005, 20.0)
    assert scn.link_seeds() == {("L", "F1"): 42}
    again = parse_scenario(scn.resolved_dict())
    assert again.to_sim_config() == scn.to_sim_config()


def test_json_schema_describes_the_file() -> None:
    schema = json_schema()
    json.dumps(schema)
    assert {"scenario", "bus", "reference", "defaults", "cars", "links"} <= set(
        schema["properties"])
    assert schema["required"] == ["scenario", "cars"]
    assert schema["additionalProperties"] is False
    car = schema["$defs"]["CarSection"]
    assert car["additionalProperties"] is False
    assert {"id", "role", "follows", "delay_s", "observer", "initial", "clock"} <= set(
        car["properties"])
    assert "from" in schema["$defs"]["LinkSection"]["properties"]


def test_car_lookup_names_the_known_cars() -> None:
    scn = load_scenario(DEFAULT_SCENARIO)
    assert scn.car_config("F1").follows == "L"
    with pytest.raises(ValueError, match="no car 'X'.*L, F1"):
        scn.car("X")


# --------------------------------------------------------------------------- malformed files
def test_unknown_field_is_an_error_with_a_suggestion(tmp_path: Path) -> None:
    _, errs = _errors(tmp_path, PAIR.replace('name = "t"', 'name = "t"\nduraton_s = 3'))
    assert len(errs) == 1
    assert errs[0].startswith("scenario.duraton_s: unknown field (did you mean 'duration_s'?)")


def test_unknown_field_in_a_car_table_names_the_car(tmp_path: Path) -> None:
    text = PAIR + "[cars.observer]\nwn_rad = 3.0\n"
    _, errs = _errors(tmp_path, text)
    assert errs == [e for e in errs if e.startswith("cars[1] (F1).observer.wn_rad: unknown field")]
    assert "did you mean 'wn_radps'" in errs[0]


def test_wrong_type_and_range_are_errors_with_the_value(tmp_path: Path) -> None:
    text = PAIR.replace('name = "t"', 'name = "t"\ncontrol_rate_hz = "fast"')
    text += "clutch_eps_s = -1.0\n"
    _, errs = _errors(tmp_path, text)
    assert "scenario.control_rate_hz: Input should be a valid number (got 'fast')" in errs
    assert any(e.startswith("cars[1] (F1).clutch_eps_s: Input should be greater than 0")
               and "(got -1.0)" in e for e in errs)


def test_bad_toml_gives_line_and_column(tmp_path: Path) -> None:
    _, errs = _errors(tmp_path, '[scenario]\nname = "x"\nduration_s = = 3\n')
    assert len(errs) == 1
    assert errs[0].startswith("TOML syntax error:")
    assert "line 3" in errs[0] and "column" in errs[0]


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="missing.toml: file not found"):
        load_scenario(tmp_path / "missing.toml")


def test_missing_leader(tmp_path: Path) -> None:
    text = '[scenario]\nname = "t"\n[[cars]]\nid = "A"\nrole = "follower"\nfollows = "B"\n'
    text += '[[cars]]\nid = "B"\nrole = "follower"\nfollows = "A"\n'
    _, errs = _errors(tmp_path, text)
    assert 'cars: no car has role = "leader"; exactly one is needed' in errs


def test_two_leaders(tmp_path: Path) -> None:
    _, errs = _errors(tmp_path, PAIR + LEADER.replace('"L"', '"L2"'))
    assert any(e.startswith("cars: exactly one leader is allowed, found 2") for e in errs)


def test_follower_following_a_missing_car(tmp_path: Path) -> None:
    _, errs = _errors(tmp_path, PAIR.replace('follows = "L"', 'follows = "Lx"'))
    assert len(errs) == 1
    assert errs[0].startswith("cars[1] (F1).follows: no car has id 'Lx' (did you mean 'L'?)")


def test_cycle(tmp_path: Path) -> None:
    text = PAIR + '[[cars]]\nid = "A"\nrole = "follower"\nfollows = "B"\n'
    text += '[[cars]]\nid = "B"\nrole = "follower"\nfollows = "A"\n'
    _, errs = _errors(tmp_path, text)
    cycles = [e for e in errs if "cycle" in e]
    assert len(cycles) == 1  # reported once, not once per car on it
    assert cycles[0].startswith("cars[2] (A).follows: cycle (A -> B -> A")


def test_follower_cannot_follow_itself(tmp_path: Path) -> None:
    _, errs = _errors(tmp_path, PAIR.replace('follows = "L"', 'follows = "F1"'))
    assert errs == ["cars[1] (F1).follows: a car cannot follow itself"]


def test_bad_links(tmp_path: Path) -> None:
    text = PAIR + '[[cars]]\nid = "F2"\nrole = "follower"\nfollows = "F1"\n'
    text += '[[links]]\nfrom = "L"\nto = "F2"\n'  # F2 follows F1, not L
    text += '[[links]]\nfrom = "F1"\nto = "L"\n'  # to the leader
    text += '[[links]]\nfrom = "L"\nto = "Z"\n'  # unknown car
    text += '[[links]]\nfrom = "F1"\nto = "F2"\n[[links]]\nfrom = "F1"\nto = "F2"\n'
    _, errs = _errors(tmp_path, text)
    assert errs == [
        "links[0]: a link joins a follower to the car it follows (L -> F2 given, but F2 "
        "follows 'F1')",
        "links[1]: a link joins a follower to the car it follows (F1 -> L given, but L is the "
        "leader)",
        "links[2].to: no car has id 'Z'; cars: L, F1, F2",
        "links[4]: duplicate link F1 -> F2 (also links[3])",
    ]


def test_bad_impairment_is_located(tmp_path: Path) -> None:
    text = PAIR + '[[links]]\nfrom = "L"\nto = "F1"\n[links.impairment]\n'
    text += 'jitter = { kind = "uniform", high_s = -0.1 }\nloss = { kind = "bernouli", p = 0.1 }\n'
    _, errs = _errors(tmp_path, text)
    assert any(e.startswith("links[0].impairment.jitter.high_s: Input should be greater") for e in
               errs)
    assert any(e.startswith("links[0].impairment.loss: Input tag 'bernouli'") for e in errs)


def test_ids_unique_and_well_formed(tmp_path: Path) -> None:
    text = PAIR + '[[cars]]\nid = "F1"\nrole = "follower"\nfollows = "L"\n'
    text += '[[cars]]\nid = "bad id"\nrole = "follower"\nfollows = "L"\n'
    _, errs = _errors(tmp_path, text)
    assert "cars[2].id: duplicate id 'F1' (also cars[1])" in errs
    assert any(e.startswith("cars[3] (bad id).id: id 'bad id' must match [A-Za-z0-9_-]+")
               for e in errs)


def test_rates_and_delay(tmp_path: Path) -> None:
    text = PAIR.replace('name = "t"', 'name = "t"\npublish_rate_hz = 2000.0')
    text += "delay_s = 0.0\n"
    _, errs = _errors(tmp_path, text)
    assert "scenario.publish_rate_hz: 2000 Hz must be <= control_rate_hz (1000 Hz)" in errs
    assert any(e.startswith("cars[1] (F1).delay_s: Input should be greater than 0") for e in errs)
    _, errs = _errors(tmp_path, PAIR.replace('name = "t"', 'name = "t"\ncontrol_rate_hz = 0'))
    assert any(e.startswith("scenario.control_rate_hz: Input should be greater than 0")
               for e in errs)


def test_role_rules(tmp_path: Path) -> None:
    no_initial = PAIR.replace(
        'initial = { x_m = 2.3, y_m = -0.3, theta_rad = 1.2707963267948966, v_mps = 0.4 }\n', "")
    _, errs = _errors(tmp_path, no_initial)
    assert len(errs) == 1 and errs[0].startswith("cars[0] (L).initial: the leader needs")
    _, errs = _errors(tmp_path, PAIR.replace('follows = "L"\n', ""))
    assert errs[0].startswith("cars[1] (F1).follows: a follower needs the id")
    _, errs = _errors(tmp_path, PAIR.replace('role = "leader"', 'role = "leader"\nfollows = "F1"'))
    assert errs[0].startswith("cars[0] (L).follows: a leader follows no car")


def test_observer_design_errors(tmp_path: Path) -> None:
    both = PAIR + "[cars.observer]\nzeta = 1.0\npoles = [-1, -2, -3, -4, -5]\n"
    _, errs = _errors(tmp_path, both)
    assert errs[0].startswith("cars[1] (F1).observer.poles: give either poles or zeta")
    count = PAIR + "[cars.observer]\npoles = [-1, -2, -3]\n"
    _, errs = _errors(tmp_path, count)
    assert errs == ["cars[1] (F1).observer: observer needs n + p = 5 poles, got 3"]
    unstable = PAIR + "[cars.observer]\npoles = [-1, -2, -3, -4, 5]\n"
    _, errs = _errors(tmp_path, unstable)
    assert "open left half plane" in errs[0]
    bad = PAIR + '[cars.observer]\npoles = [-1, -2, -3, -4, "x"]\n'
    _, errs = _errors(tmp_path, bad)
    assert errs == ["cars[1] (F1).observer.poles: pole 4: expected a number or [re, im], got 'x'"]


def test_bad_value_in_defaults_is_reported_once_at_defaults(tmp_path: Path) -> None:
    text = PAIR.replace('name = "t"\n', 'name = "t"\n[defaults.car.observer]\nwn_radps = -1.0\n')
    _, errs = _errors(tmp_path, text)
    assert errs == ["defaults.car.observer.wn_radps: Input should be greater than 0 (got -1.0)"]


def test_defaults_cannot_set_identity_fields(tmp_path: Path) -> None:
    text = PAIR.replace('name = "t"\n', 'name = "t"\n[defaults.car]\nfollows = "L"\n')
    _, errs = _errors(tmp_path, text)
    assert errs and all(e.startswith("defaults.car.follows: unknown field") for e in errs)


def test_unknown_reference_kind_and_parameter(tmp_path: Path) -> None:
    _, errs = _errors(tmp_path, PAIR + '[reference]\nkind = "spiral"\n')
    assert len(errs) == 1 and errs[0].startswith("reference: Input tag 'spiral'")
    _, errs = _errors(tmp_path, PAIR + '[reference]\nkind = "circle"\nradius = 3.0\n')
    assert errs[0].startswith("reference.radius: unknown field (did you mean 'radius_m'?)")
    _, errs = _errors(tmp_path, PAIR + '[reference]\nkind = "line"\nvx_mps = 0.0\n')
    assert errs == ["reference: StraightLine: velocity must be non-zero"]


def test_every_problem_is_reported_on_its_own_line(tmp_path: Path) -> None:
    text = PAIR.replace('name = "t"', 'name = "t"\nduraton_s = 3\nseed = -1')
    text = text.replace('follows = "L"', 'follows = "Q"\nclutch_eps_s = "x"')
    _, errs = _errors(tmp_path, text)
    heads = sorted(e.split(":")[0] for e in errs)
    assert heads == ["cars[1] (F1).clutch_eps_s", "cars[1] (F1).follows", "scenario.duraton_s",
                     "scenario.seed"]


def test_parse_scenario_validates_dicts() -> None:
    with pytest.raises(ScenarioError) as info:
        parse_scenario({"scenario": {"name": "x"}, "cars": []}, "inline")
    assert str(info.value) == "inline: cars: List should have at least 1 item after validation, " \
                              "not 0"
    scn = parse_scenario(load_scenario(DEFAULT_SCENARIO).resolved_dict())
    assert isinstance(scn, Scenario) and scn.source is None


def test_a_car_may_not_take_a_reserved_liveliness_id():
    import tomllib

    from bus.keys import LAUNCHER_ID
    from formation.scenario.document import ScenarioError, parse_scenario
    from tests.helpers.e2e import ROOT

    text = (ROOT / "scenarios" / "paper.toml").read_text().replace('id = "F1"',
                                                                   f'id = "{LAUNCHER_ID}"')
    text = text.replace('follows = "F1"', f'follows = "{LAUNCHER_ID}"')
    with pytest.raises(ScenarioError, match=r"cars\[1\]\.id: '__launcher__' is reserved"):
        parse_scenario(tomllib.loads(text), "reserved.toml")
