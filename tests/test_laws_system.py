"""Every law in every kind of run: distributed on the real clock, on the virtual clock (equal to
one process, table for table) and a user law from a file outside the repository.

The default suite runs Kanayama's law on the virtual clock and the user law of
docs/controllers.md (written to a temporary directory, found through PYTHONPATH) distributed on
the real clock; the slow suite runs the three baselines both ways.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from formation.analysis.metrics_file import load_metrics
from formation.launch.inprocess import run_inprocess
from formation.rundir.directory import read_table
from tests.helpers.e2e import ROOT, SCENARIOS, launch, stop_all, wait_exit
from tests.test_virtual_clock import _assert_equal_runs

PAPER = (SCENARIOS / "paper.toml").read_text(encoding="utf-8")
F1 = 'delay_s = 0.5                       # T: tracks p_L(t - T)\n'
COLUMNS = {"kanayama": ("xe_m", "ye_m", "thetae_rad", "lyapunov_m2"), "dfl_pd": (),
           "desai": ("l_m", "psi_rad"), "my_law:BoundedPD": ("feedback_mps2",)}


def _scenario(tmp_path: Path, law: str, leader_law: str | None = None) -> Path:
    assert PAPER.count(F1) == 1
    text = PAPER.replace(F1, F1 + f'controller.law = "{law}"\n')
    if leader_law is not None:
        head = 'role = "leader"                     # required; "leader" | "follower"\n'
        text = text.replace(head, head + f'controller.law = "{leader_law}"\n')
    path = tmp_path / f"paper_{re.sub(r'[^a-z_]', '_', law)}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _run(scenario: Path, out: Path, *extra: str, env: dict[str, str] | None = None) -> None:
    run = launch(scenario, out, *extra, "--quiet", env=env)
    try:
        rc = wait_exit(run, 300)
    finally:
        stop_all(run)
    assert rc == 0, f"exit {rc}\n{run.stdout()[-3000:]}\n{run.stderr()[-3000:]}"


def _virtual_equals_inprocess(tmp_path: Path, scenario: Path, duration_s: float) -> None:
    _run(scenario, tmp_path / "virtual", "--clock", "virtual", "--duration", str(duration_s))
    inproc = run_inprocess(scenario, tmp_path / "inproc", duration_s=duration_s, plots=False)
    _assert_equal_runs(tmp_path / "virtual", inproc, ["L", "F1"])


@pytest.mark.integration
@pytest.mark.slow
def test_kanayama_on_the_virtual_clock_equals_one_process(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, "kanayama")
    _virtual_equals_inprocess(tmp_path, scenario, 4.0)
    F = read_table(tmp_path / "virtual" / "cars" / "F1.parquet")
    assert set(COLUMNS["kanayama"]) <= set(F) and "z1x_true" not in F  # no GPI observer
    assert "z1x_true" in read_table(tmp_path / "virtual" / "cars" / "L.parquet")


def user_law_source() -> str:
    """The complete user law of docs/controllers.md (its first python block)."""
    text = (ROOT / "docs" / "controllers.md").read_text(encoding="utf-8")
    block = re.search(r"^```python\n(.*?)^```", text, re.S | re.M)
    assert block is not None, "docs/controllers.md has no python block"
    return block.group(1)


@pytest.mark.integration
@pytest.mark.slow
def test_a_user_law_from_outside_the_repository_runs_distributed(tmp_path: Path) -> None:
    source = user_law_source()
    assert len(source.splitlines()) < 40  # "a complete user law in under 40 lines"
    laws = tmp_path / "laws"  # outside the repository: found through PYTHONPATH
    laws.mkdir()
    (laws / "my_law.py").write_text(source, encoding="utf-8")
    assert not laws.resolve().is_relative_to(ROOT)
    scenario = _scenario(tmp_path, "my_law:BoundedPD")
    scenario.write_text(scenario.read_text() + "\n[cars.controller.options]\na_max_mps2 = 3.0\n")
    out = tmp_path / "run"
    _run(scenario, out, "--duration", "8", env={"PYTHONPATH": str(laws)})
    F = read_table(out / "cars" / "F1.parquet")
    assert "feedback_mps2" in F and "bx_mps2" not in F
    assert 0.0 < np.nanmax(F["feedback_mps2"]) <= 3.0  # its option reached it
    m = load_metrics(out)
    assert m.run.mode == "distributed" and m.run.clock == "real"  # type: ignore[union-attr]
    f1 = m.cars["F1"]
    print(f"\nuser law, distributed: F1 rms {f1.rms_error_m:.2e} m, max {f1.max_error_m:.2e} m")
    assert not f1.diverged and f1.max_error_m is not None and f1.max_error_m < 0.1
    assert f1.guards is not None and f1.guards.reversal == 0


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("law", ["kanayama", "dfl_pd", "desai"])
def test_each_baseline_runs_distributed_and_on_the_virtual_clock(tmp_path: Path,
                                                                   law: str) -> None:
    leader = None if law == "desai" else law  # Desai's is a follower law: the leader keeps GPI
    scenario = _scenario(tmp_path, law, leader)
    real = tmp_path / "real"
    _run(scenario, real, "--duration", "20")
    m = load_metrics(real)
    F = read_table(real / "cars" / "F1.parquet")
    assert set(COLUMNS[law]) <= set(F)
    for cid in ("L", "F1"):
        c = m.cars[cid]
        print(f"\n{law} distributed: {cid} rms {c.rms_error_m:.2e} m, last 10 s "
              f"{c.rms_error_last10s_m:.2e} m")
        assert not c.diverged and c.rms_error_last10s_m is not None
        assert c.rms_error_last10s_m < 2e-3
    _virtual_equals_inprocess(tmp_path, scenario, 10.0)
