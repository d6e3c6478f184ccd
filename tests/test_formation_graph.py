"""agents.formation_graph (validation, chain order, depth, offset rule) and
`formation scenario chain`."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from agents.config import CarConfig, InitialState, SimConfig
from agents.formation_graph import FormationError, FormationGraph, graph_problems
from agents.harness import resolve_initial_states
from agents.plant import preroll_state
from formation.cli.app import main
from formation.scenario.document import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _nodes(*spec: tuple[str, str, str | None]) -> list[dict]:
    return [{"id": i, "role": r, "follows": f} for i, r, f in spec]


@pytest.mark.parametrize("spec, needle", [
    ((("A", "follower", "B"), ("B", "follower", "A")), 'no car has role = "leader"'),
    ((("L", "leader", None), ("M", "leader", None)), "exactly one leader is allowed, found 2"),
    ((("L", "leader", None), ("F", "follower", "Lx")), "(did you mean 'L'?)"),
    ((("L", "leader", None), ("F", "follower", "F")), "cannot follow itself"),
    ((("L", "leader", None), ("L", "follower", "L")), "duplicate id 'L'"),
    ((("L", "leader", None), ("A", "follower", "B"), ("B", "follower", "A")), "cycle (A -> B"),
    ((("L", "leader", "F"), ("F", "follower", "L")), "a leader follows no car"),
    ((("L", "leader", None), ("F", "follower", None)), "must name the car it follows"),
    ((("L", "pilot", None),), "must be 'leader' or 'follower'"),
])
def test_every_rule_is_enforced(spec, needle) -> None:
    problems = list(graph_problems(_nodes(*spec)))
    assert any(needle in p for p in problems), problems
    with pytest.raises(FormationError, match="exactly one leader"):
        FormationGraph.of(_nodes(*spec))


def test_order_depth_paths_and_delays_of_a_tree() -> None:
    # given out of order: B2 before its predecessor B1, a branch A1 off the leader
    g = FormationGraph.of(_nodes(("B2", "follower", "B1"), ("L", "leader", None),
                                 ("B1", "follower", "L"), ("A1", "follower", "L")))
    assert g.leader == "L"
    assert g.order == ("L", "B1", "A1", "B2")
    assert g.depth == {"B2": 2, "L": 0, "B1": 1, "A1": 1}
    assert g.path_from_leader("B2") == ("B1", "B2")
    assert g.path_from_leader("L") == ()
    assert g.followers_of("L") == ("B1", "A1")
    d = g.cumulative({"L": 0.0, "B1": 0.5, "B2": 0.25, "A1": 0.1})
    assert d == {"B2": 0.75, "L": 0.0, "B1": 0.5, "A1": 0.1}


def test_the_harness_now_rejects_two_leaders() -> None:
    cars = (CarConfig("L", "leader", initial=InitialState(0, 0, 0, 1)),
            CarConfig("M", "leader", initial=InitialState(0, 1, 0, 1)))
    with pytest.raises(ValueError, match="exactly one leader is allowed"):
        resolve_initial_states(SimConfig(cars=cars))


def test_offset_rule_along_a_chain_written_out() -> None:
    """Design notes: F_k at p_{k-1}(-T) + s_k (0.3, -0.3), heading theta_{k-1} - 0.3 s_k,
    0.32 m/s, s_k = +1 odd k, -1 even k; T differs per car here."""
    lead = InitialState(2.3, -0.3, math.pi / 2 - 0.3, 0.4)
    cars = (CarConfig("F2", "follower", follows="F1", delay_s=0.25),
            CarConfig("L", "leader", initial=lead),
            CarConfig("F1", "follower", follows="L", delay_s=0.5))
    res = {c.car_id: c.initial for c in resolve_initial_states(SimConfig(cars=cars)).cars}
    prev = lead
    for cid, k, T in (("F1", 1, 0.5), ("F2", 2, 0.25)):
        s = 1.0 if k % 2 else -1.0
        x, y = (prev.x_m - T * prev.v_mps * math.cos(prev.theta_rad),
                prev.y_m - T * prev.v_mps * math.sin(prev.theta_rad))
        got = res[cid]
        assert (got.x_m, got.y_m) == pytest.approx((x + 0.3 * s, y - 0.3 * s), abs=1e-12)
        assert got.theta_rad == pytest.approx(prev.theta_rad - 0.3 * s, abs=1e-12)
        assert got.v_mps == 0.32
        assert preroll_state(prev, -T)[:2] == pytest.approx([x, y], abs=1e-12)
        prev = got
    assert res["L"] == lead


def test_scenario_order_and_depth_come_from_the_graph() -> None:
    scn = load_scenario(ROOT / "scenarios" / "chain5.toml")
    assert scn.chain_order() == ("L", "F1", "F2", "F3", "F4", "F5")
    assert [scn.depth(c) for c in scn.car_ids] == [0, 1, 2, 3, 4, 5]


# --------------------------------------------------------------- formation scenario chain
def test_scenario_chain_writes_a_valid_chain(tmp_path: Path, capsys) -> None:
    base = ROOT / "scenarios" / "chain5.toml"
    out = tmp_path / "c7.toml"
    assert main(["scenario", "chain", "7", "--base", str(base), "-o", str(out)]) == 0
    raw = tomllib.loads(out.read_text())
    b = tomllib.loads(base.read_text())
    assert raw["defaults"] == b["defaults"] and raw["reference"] == b["reference"]
    assert {k: v for k, v in raw["scenario"].items() if k not in ("name", "description")} == {
        k: v for k, v in b["scenario"].items() if k not in ("name", "description")}
    assert raw["cars"][0] == next(c for c in b["cars"] if c["role"] == "leader")
    assert all("initial" not in c for c in raw["cars"][1:])
    scn = load_scenario(out)
    assert scn.name == "chain7"
    assert scn.car_ids == ("L", "F1", "F2", "F3", "F4", "F5", "F6", "F7")
    assert [scn.car(f"F{k}").follows for k in range(1, 8)] == ["L"] + [f"F{k}" for k in
                                                                      range(1, 7)]
    sim = scn.to_sim_config()
    base_sim = load_scenario(base).to_sim_config()
    assert sim.cars[:6] == base_sim.cars[:6]  # same options and offset-rule starts
    assert main(["scenario", "chain", "2", "--base", str(base)]) == 0
    assert 'follows = "F1"' in capsys.readouterr().out


def test_scenario_chain_bad_input(tmp_path: Path, capsys) -> None:
    base = ROOT / "scenarios" / "chain5.toml"
    assert main(["scenario", "chain", "0", "--base", str(base)]) == 2
    assert "N: the number of followers" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('[scenario]\nname = "x"\n[[cars]]\nid = "L"\nrole = "follower"\n')
    assert main(["scenario", "chain", "3", "--base", str(bad)]) == 2
    assert "bad.toml" in capsys.readouterr().err
    assert main(["scenario", "chain", "3", "--base", str(tmp_path / "missing.toml")]) == 2
