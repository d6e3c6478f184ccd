"""A diverging car is caught: envelope, braking to rest, metrics cut at detection, summary,
and a publish path that never raises on the car's own state."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agents.config import CarConfig, DivergenceOptions, InitialState, SimConfig, TimingConfig
from agents.control_output import MODE_DIVERGED
from agents.harness import simulate
from agents.string_stability import analyze
from bus.messages import PoseSample
from formation.analysis.metrics_file import load_metrics
from formation.analysis.metrics_model import Metrics
from formation.analysis.summary import summary_table
from formation.launch.inprocess import run_inprocess
from formation.scenario.chain import chain_text
from formation.scenario.document import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
LEAD = InitialState(2.3, -0.3, math.pi / 2 - 0.3, 0.4)


def _pair(div_f: DivergenceOptions, div_l: DivergenceOptions | None = None) -> SimConfig:
    lead = CarConfig("L", "leader", initial=LEAD, divergence=div_l or DivergenceOptions())
    fol = CarConfig("F1", "follower", follows="L", divergence=div_f)
    return SimConfig(cars=(lead, fol), timing=TimingConfig(duration_s=3.0))


def test_a_follower_outside_its_error_envelope_is_braked_to_rest() -> None:
    # The offset-rule start is 0.42 m off the reference: outside an envelope of 0.2 m.
    res = simulate(_pair(DivergenceOptions(max_error_m=0.2, stop_decel_mps2=1.0)))
    F, L = res.telemetry["F1"], res.telemetry["L"]
    hit = np.flatnonzero(F["mode"] == MODE_DIVERGED)
    assert hit.size and hit[0] <= 1  # detected at the first engaged tick
    assert np.all(F["mode"][hit[0]:] == MODE_DIVERGED)  # latched
    v = F["v_mps"][hit[0]:]
    assert np.all(np.diff(v) <= 1e-15) and abs(v[-1]) < 1e-12  # brakes monotonically, rests
    t_stop = F["t_s"][hit[0]:][np.argmax(np.abs(v) < 1e-12)]
    assert t_stop <= F["t_s"][hit[0]] + 0.321 / 1.0 + 0.002  # v / decel
    assert np.all(F["w_radps"][hit[0]:] == 0.0)
    assert np.ptp(F["x_m"][-100:]) < 1e-12  # at rest: the position no longer changes
    assert not np.any(L["mode"] == MODE_DIVERGED)  # the leader is unaffected


def test_a_leader_above_its_speed_envelope_is_caught() -> None:
    res = simulate(_pair(DivergenceOptions(), DivergenceOptions(max_speed_mps=0.3)))
    L = res.telemetry["L"]
    assert L["mode"][0] == MODE_DIVERGED and abs(L["v_mps"][-1]) < 1e-12


def test_divergence_options_are_validated() -> None:
    base = {"scenario": {"name": "x"}, "cars": [
        {"id": "L", "role": "leader", "initial": {"x_m": 0, "y_m": 0, "theta_rad": 0,
                                                  "v_mps": 1}, "divergence": {"max_error_m": 0}}]}
    with pytest.raises(ValueError, match=r"cars\[0\] \(L\)\.divergence\.max_error_m"):
        parse_scenario(base)
    base["cars"][0]["divergence"] = {"max_speed_mps": 3.0}
    cfg = parse_scenario(base).to_sim_config().cars[0]
    assert cfg.divergence == DivergenceOptions(max_speed_mps=3.0)


def test_the_publish_path_never_raises_on_the_cars_own_state() -> None:
    from formation.process.car import CarProcess

    class _Pub:
        def __init__(self) -> None:
            self.sent: list[PoseSample] = []

        def put(self, s: PoseSample) -> None:
            self.sent.append(s)

    cp = object.__new__(CarProcess)  # only the publish path: no session, no loop
    cp.car_id, cp._pose_seq, cp.pose_pub, cp.incarnation = "F1", 0, _Pub(), 1
    cp.publish_pose(1.0, np.array([2e6, 0.0]))  # beyond the message's position range
    cp.publish_pose(1.01, np.array([1.0, math.nan]))
    assert cp.pose_pub.sent == [] and cp.poses_unpublishable == 2
    cp.publish_pose(1.02, np.array([1.0, 2.0]))
    assert [(s.seq, s.x_m, s.y_m) for s in cp.pose_pub.sent] == [(0, 1.0, 2.0)]


def _all_errors(metrics: Metrics) -> list[float]:
    keys = ("rms_error_m", "max_error_m", "rms_error_last10s_m", "max_error_last10s_m",
            "max_error_blend_m", "global_rms_error_m", "global_max_error_m",
            "global_rms_error_last10s_m")
    return [v for c in metrics.cars.values() for k in keys if (v := getattr(c, k)) is not None]


def run_paper_chain(n: int, duration_s: float, tmp_path: Path) -> tuple[Metrics, dict, str]:
    """The paper-literal predecessor chain (chain5's options) of n followers, in one process."""
    import tomllib

    base = ROOT / "scenarios" / "chain5.toml"
    path = tmp_path / f"p{n}.toml"
    path.write_text(chain_text(tomllib.loads(base.read_text()), n, str(base)))
    scn = load_scenario(path)
    run = run_inprocess(scn, tmp_path / "run", duration_s=duration_s, plots=False)
    metrics = load_metrics(run)
    from formation.rundir.directory import RunDirectory

    tel = RunDirectory.open(run).read_telemetry()
    return metrics, tel, summary_table(metrics)


def test_paper_chain_of_12_diverges_is_flagged_and_reports_no_runaway(tmp_path: Path) -> None:
    """Without detection F10 of this chain leaves the circle at 25 m/s; with it every
    car that leaves the envelope is flagged, braked to rest, and no reported error is a runaway
    number."""
    metrics, tel, summary = run_paper_chain(12, 10.0, tmp_path)
    div = {c: m.diverged_at_s for c, m in metrics.cars.items() if m.diverged}
    assert div, "the paper-literal chain of 12 was expected to diverge"
    env = DivergenceOptions()
    for cid, t_div in div.items():
        assert f"DIVERGED: {cid} left its envelope at t = {t_div:.3f} s" in summary
        t, v = tel[cid]["t_s"], np.abs(tel[cid]["v_mps"])
        assert np.max(v) <= env.max_speed_mps + 1.0  # caught near the envelope
        after = t >= t_div
        v0 = v[after][0]  # braked at stop_decel from the detection on, to rest
        bound = np.maximum(0.0, v0 - env.stop_decel_mps2 * (t[after] - t_div - 1e-3))
        assert np.all(v[after] <= bound + 1e-9)
    errs = _all_errors(metrics)
    assert all(math.isfinite(e) for e in errs)
    assert max(errs) < env.max_error_m + 1.0  # reported errors stopped at detection
    first = min(metrics.cars[c].chain_position for c in div)
    assert first >= 5  # chain5 itself converges
    a = analyze(load_scenario(tmp_path / "p12.toml").to_sim_config())
    assert a.followers[-1].amplification > 1e3 and not a.string_stable


@pytest.mark.slow
def test_paper_chain_of_20_all_40s(tmp_path: Path) -> None:
    metrics, tel, summary = run_paper_chain(20, 40.0, tmp_path)
    print("\n" + summary)
    errs = _all_errors(metrics)
    assert max(errs) < 1000.0 and all(math.isfinite(e) for e in errs)
    env = DivergenceOptions()
    for cid, m in metrics.cars.items():
        if m.role != "follower":
            continue
        # every car either stayed inside the envelope all run (flag false) or was flagged
        speed_ok = np.max(np.abs(tel[cid]["v_mps"])) <= env.max_speed_mps
        assert m.diverged or speed_ok
        if m.diverged:
            assert abs(tel[cid]["v_mps"][-1]) < 1e-9
    assert any(m.diverged for m in metrics.cars.values())
    a = analyze(replace(load_scenario(tmp_path / "p20.toml").to_sim_config()))
    print("\n".join(f"{f.car_id}: predicted amplification {f.amplification:.3g}"
                    for f in a.followers))
    assert a.followers[-1].amplification > 1e6
