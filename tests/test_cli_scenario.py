"""The `formation` CLI: `scenario` subcommands, argument parsing and lazy dispatch."""

from __future__ import annotations

import json
import subprocess
import sys
import types
from pathlib import Path

import pytest

from formation.cli import app as cli
from formation.scenario.document import DEFAULT_SCENARIO, SCENARIO_DIR, json_schema, load_scenario

BAD = """[scenario]
name = "bad"
duraton_s = 3
[[cars]]
id = "L"
role = "leader"
initial = { x_m = 0, y_m = 0, theta_rad = 0, v_mps = 1 }
[[cars]]
id = "F1"
role = "follower"
follows = "Lx"
"""


@pytest.fixture
def bad_file(tmp_path: Path) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(BAD, encoding="utf-8")
    return path


def test_check_ok(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["scenario", "check", str(DEFAULT_SCENARIO)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 1
    assert out[0].startswith(f"OK   {DEFAULT_SCENARIO}: paper: 2 cars (L leads; F1 follows L ")
    assert "paper_blend reference, 40 s at 1000 Hz control / 100 Hz publish" in out[0]


def test_check_reports_every_problem_with_file_and_path(
    bad_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["scenario", "check", str(bad_file)]) == 2
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"FAIL {bad_file}"
    assert out[1].startswith(f"  {bad_file}: scenario.duraton_s: unknown field")
    assert out[2].startswith(f"  {bad_file}: cars[1] (F1).follows: no car has id 'Lx'")
    assert len(out) == 3


def test_check_many_files_checks_all(bad_file: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    shipped = sorted(str(p) for p in SCENARIO_DIR.glob("*.toml"))
    missing = tmp_path / "missing.toml"
    rc = cli.main(["scenario", "check", *shipped, str(bad_file), str(missing)])
    assert rc == 2
    out = capsys.readouterr().out
    assert sum(line.startswith("OK   ") for line in out.splitlines()) == len(shipped)
    assert f"FAIL {bad_file}" in out
    assert f"FAIL {missing}\n  {missing}: file not found" in out
    assert out.rstrip().endswith(f"{len(shipped)} of {len(shipped) + 2} scenario file(s) valid")
    assert cli.main(["scenario", "check", *shipped]) == 0


def test_schema_to_file_and_stdout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "schema.json"
    assert cli.main(["scenario", "schema", "-o", str(target)]) == 0
    assert json.loads(target.read_text(encoding="utf-8")) == json_schema()
    capsys.readouterr()
    assert cli.main(["scenario", "schema"]) == 0
    assert json.loads(capsys.readouterr().out)["title"] == "formation scenario file"


def test_resolve(capsys: pytest.CaptureFixture[str], bad_file: Path) -> None:
    assert cli.main(["scenario", "resolve", str(DEFAULT_SCENARIO)]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got == load_scenario(DEFAULT_SCENARIO).resolved_dict()
    assert got["cars"][1]["initial"]["v_mps"] == 0.32
    assert cli.main(["scenario", "resolve", str(bad_file)]) == 2
    assert "scenario.duraton_s" in capsys.readouterr().err


def test_help_lists_every_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("run", "car", "record", "plot", "compose", "router", "scenario", "--log-level"):
        assert name in out
    assert cli.main(["scenario", "--help"]) == 0
    out = capsys.readouterr().out
    for name in ("check", "schema", "resolve"):
        assert name in out


def test_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 2
    assert cli.main(["scenario", "check"]) == 2
    assert cli.main(["car", "--scenario", "x.toml"]) == 2  # --car is required
    assert cli.main(["--log-level", "loud", "scenario", "schema"]) == 2
    assert "required" in capsys.readouterr().err


def _fake_module(monkeypatch: pytest.MonkeyPatch, name: str, func: str, rc: int) -> list:
    calls: list = []
    module = sys.modules.get(name)
    if not getattr(module, "_fake", False):  # one fake module may stand for several handlers
        module = types.ModuleType(name)
        module._fake = True  # type: ignore[attr-defined]

    def handler(args):  # noqa: ANN001, ANN202 - stands for the real cli_* function
        calls.append(args)
        return rc

    setattr(module, func, handler)
    monkeypatch.setitem(sys.modules, name, module)
    return calls


def test_run_dispatches_lazily_with_the_packaged_default(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _fake_module(monkeypatch, "formation.cli.run", "cli_run", 0)
    assert cli.main(["run", "--inprocess", "--duration", "2.5", "--quiet"]) == 0
    (args,) = calls
    assert Path(args.scenario) == DEFAULT_SCENARIO and Path(args.scenario).is_file()
    assert (args.inprocess, args.duration, args.quiet, args.out) == (True, 2.5, True, None)
    assert args.log_level == "warning"
    assert cli.main(["--log-level", "info", "run", "other.toml", "--out", "d"]) == 0
    assert (calls[1].scenario, calls[1].out, calls[1].log_level) == ("other.toml", "d", "info")


def test_car_record_plot_compose_arguments(monkeypatch: pytest.MonkeyPatch) -> None:
    car = _fake_module(monkeypatch, "formation.cli.processes", "cli_car", 3)
    rec = _fake_module(monkeypatch, "formation.cli.processes", "cli_record", 0)
    plot = _fake_module(monkeypatch, "formation.cli.tools", "cli_plot", 0)
    comp = _fake_module(monkeypatch, "formation.cli.tools", "cli_compose", 0)
    argv = ["car", "--scenario", "s.toml", "--car", "F1", "--run-id", "r1", "--connect",
            "tcp/127.0.0.1:1", "tcp/127.0.0.1:2", "--connect", "tcp/127.0.0.1:3",
            "--epoch-wait-s", "4", "--log-level", "debug"]
    assert cli.main(argv) == 3  # the handler's exit code is passed through
    a = car[0]
    assert (a.scenario, a.car, a.run_id, a.epoch_wait_s, a.log_level) == (
        "s.toml", "F1", "r1", 4.0, "debug")
    assert a.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2", "tcp/127.0.0.1:3"]
    assert cli.main(["record", "--scenario", "s.toml", "--run-id", "r", "--out", "o"]) == 0
    assert (rec[0].scenario, rec[0].run_id, rec[0].out, rec[0].connect) == ("s.toml", "r", "o",
                                                                            None)
    assert cli.main(["plot", "runs/x"]) == 0 and plot[0].run == "runs/x"
    assert cli.main(["compose", "scenarios/paper.toml", "-o", "c.yml"]) == 0
    assert (comp[0].scenario, comp[0].output) == ("scenarios/paper.toml", "c.yml")


def test_missing_module_is_a_clear_error(monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(cli.DISPATCH, "run", "formation.no_such_module")
    assert cli.main(["run"]) == 1
    err = capsys.readouterr().err
    assert err == ("formation run: not available in this installation "
                   "(module formation.no_such_module does not exist yet)\n")
    monkeypatch.delitem(sys.modules, "formation.cli.tools", raising=False)
    _fake_module(monkeypatch, "formation.cli.tools", "something_else", 0)
    assert cli.main(["plot", "x"]) == 1
    assert "formation.cli.tools has no cli_plot(args)" in capsys.readouterr().err


def test_broken_module_is_a_clear_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "broken_formation_mod.py").write_text("import no_such_dependency_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(cli.DISPATCH, "plot", "broken_formation_mod")
    assert cli.main(["plot", "x"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("formation plot: cannot import broken_formation_mod: ")
    assert "no_such_dependency_xyz" in err and "Traceback" not in err


def test_console_script_from_another_directory(tmp_path: Path, bad_file: Path) -> None:
    exe = Path(sys.executable).with_name("formation")
    assert exe.is_file(), f"console script missing: {exe}"
    ok = subprocess.run([str(exe), "scenario", "check", str(DEFAULT_SCENARIO)], cwd=tmp_path,
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert ok.stdout.startswith(f"OK   {DEFAULT_SCENARIO}: paper: ")
    bad = subprocess.run([str(exe), "scenario", "check", bad_file.name], cwd=bad_file.parent,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert bad.stdout.splitlines()[1].startswith("  bad.toml: scenario.duraton_s: unknown field")
    assert "Traceback" not in bad.stderr
