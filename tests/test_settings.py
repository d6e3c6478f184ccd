"""The runtime settings (formation/settings.py): one typed owner of every FORMATION_* variable.

What is checked: docs/settings.md is the generator's output; every FORMATION_* name the product's
code mentions is a setting (or one docker compose reads); no product module but the settings
reads or writes the environment; values parse in one grammar, and what a launcher passes to its
children through their environment is read back unchanged; a bad value names the variable and
stops a command with exit code 2, without a traceback.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation.cli.app import main
from formation.cli.settings import settings_markdown
from formation.launch.launcher import Launcher
from formation.scenario.document import load_scenario
from formation.settings import (
    COMPOSE_VARIABLES,
    INSTEAD,
    Settings,
    SettingsError,
    env_name,
    load_settings,
)

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SETTINGS_DOC = ROOT / "docs" / "settings.md"
PRODUCT = [p for pkg in ("formation", "bus", "agents", "linklog")
           for p in sorted((ROOT / pkg).rglob("*.py"))]
VARIABLES = {env_name(f) for f in Settings.model_fields}


def test_the_reference_is_generated_from_the_model() -> None:
    assert SETTINGS_DOC.read_text(encoding="utf-8") == settings_markdown(), (
        "docs/settings.md is stale: run `formation settings --markdown > docs/settings.md`")
    for name in VARIABLES | set(COMPOSE_VARIABLES):
        assert f"`{name}`" in SETTINGS_DOC.read_text(encoding="utf-8"), name


def test_every_variable_the_code_names_is_a_setting() -> None:
    pattern = re.compile(r"(FORMATION_[A-Z0-9_]*[A-Z0-9])(_?\*)?")  # FORMATION_ZENOH_*: a group
    named = {m[0] for p in PRODUCT for m in pattern.findall(p.read_text(encoding="utf-8"))
             if not m[1]}
    assert "FORMATION_RT_PIN" in named, "the scan misses what it looks for"
    unknown = named - VARIABLES - set(COMPOSE_VARIABLES) - set(INSTEAD)
    assert not unknown, f"mentioned in the code but no setting: {sorted(unknown)}"


def test_only_the_settings_module_touches_the_environment() -> None:
    reads = re.compile(r"os\.environ|os\.getenv|os\.putenv|os\.unsetenv")
    touching = [str(p.relative_to(ROOT)) for p in PRODUCT if reads.search(p.read_text())]
    assert touching == ["formation/settings.py"]


def test_values_parse_in_one_grammar_and_blank_is_unset() -> None:
    s = load_settings({
        "FORMATION_RT_PRIORITY": " Auto ", "FORMATION_RT_CPUS": "3,1, 1", "FORMATION_RT_PIN": "on",
        "FORMATION_RT_GC_FREEZE": "No", "FORMATION_ZENOH_LEASE_MS": "", "FORMATION_PKI": "pki",
        "FORMATION_ZENOH_CONNECT": "tcp/10.0.0.1:7447,tcp/router:7447",
        "FORMATION_ZENOH_LISTEN": "", "FORMATION_DURATION_S": "2.5",
    })
    assert s.rt_priority == "auto" and s.rt_cpus == (1, 3) and s.rt_pin is True
    assert s.rt_gc_freeze is False and s.rt_wake_rotate is True  # unset: the default
    assert s.zenoh_lease_ms is None and "zenoh_lease_ms" not in s.model_fields_set
    assert s.zenoh_connect == ["tcp/10.0.0.1:7447", "tcp/router:7447"]
    assert s.zenoh_listen == []  # empty: no listener, not the default
    assert s.pki == Path("pki") and s.duration_s == 2.5
    assert load_settings({"FORMATION_UID": "1000", "FORMATION_GID": "x"}) == load_settings({})


@pytest.mark.parametrize("name, value, says", [
    ("FORMATION_RT_PRIORITY", "high", "auto, off"),
    ("FORMATION_RT_PRIORITY", "100", "1..99"),
    ("FORMATION_RT_CPUS", "0;1", "CPU numbers"),
    ("FORMATION_RT_WAKE_ROTATE", "2", "boolean"),
    ("FORMATION_RT_GC_FREEZE", "sometimes", "boolean"),
    ("FORMATION_ZENOH_MODE", "server", "peer"),
    ("FORMATION_ZENOH_LISTEN", "tcp/0.0.0.0", "host>:<port"),
    ("FORMATION_ZENOH_LEASE_MS", "50", "greater than or equal to 100"),
    ("FORMATION_ZENOH_CONNECT_TIMEOUT_MS", "-2", "greater than or equal to -1"),
    ("FORMATION_DURATION_S", "0", "greater than 0"),
    ("FORMATION_VIRTUAL_WAIT_S", "inf", "finite"),
])
def test_a_bad_value_names_the_variable_and_what_it_takes(name: str, value: str,
                                                          says: str) -> None:
    with pytest.raises(SettingsError) as err:
        load_settings({name: value, "FORMATION_RT_PIN": "1"})
    (problem,) = err.value.problems  # FORMATION_RT_PIN=1 is fine
    assert problem.startswith(f"{name}={value!r}: ") and says in problem


def test_a_formation_variable_that_is_no_setting_is_refused() -> None:
    with pytest.raises(SettingsError) as err:
        load_settings({"FORMATION_RT_PRIORTY": "20", "FORMATION_RUN_ID": "r1", "PATH": "/bin"})
    problems = err.value.problems
    assert len(problems) == 2
    assert problems[0].startswith("FORMATION_RT_PRIORTY")
    assert "did you mean FORMATION_RT_PRIORITY?" in problems[0]
    assert problems[1].startswith("FORMATION_RUN_ID") and "--run-id" in problems[1]
    with pytest.raises(SettingsError) as err:  # a setting that is gone says what replaced it
        load_settings({"FORMATION_PLAIN_TABLES": "1"})
    assert "formation convert" in err.value.problems[0]


VALID = {
    "FORMATION_RT_PRIORITY": st.sampled_from(["auto", "off", "0", "1", "42", "99"]),
    "FORMATION_RT_CPUS": st.lists(st.integers(0, 63), min_size=1, max_size=4).map(
        lambda c: ",".join(map(str, c))),
    "FORMATION_RT_PIN": st.sampled_from(["0", "1", "yes", "off"]),
    "FORMATION_ZENOH_MODE": st.sampled_from(["peer", "client", "router"]),
    "FORMATION_ZENOH_CONNECT": st.lists(st.sampled_from(
        ["tcp/127.0.0.1:7447", "tcp/router:7447", "tls/[::1]:1"]), max_size=2).map(",".join),
    "FORMATION_ZENOH_LEASE_MS": st.integers(100, 600_000).map(str),
    "FORMATION_ZENOH_CONNECT_TIMEOUT_MS": st.integers(-1, 10**6).map(str),
    "FORMATION_DURATION_S": st.floats(1e-6, 1e6).map(repr),
    "FORMATION_VIRTUAL_WAIT_S": st.floats(1e-3, 1e4).map(str),
    "FORMATION_PKI": st.sampled_from(["pki", "/run/secrets"]),
}


@settings(max_examples=60, deadline=None)
@given(st.fixed_dictionaries({}, optional=VALID))
def test_what_a_child_is_given_is_read_back_unchanged(environ: dict[str, str]) -> None:
    parent = load_settings(environ)
    inherited = {"PATH": "/bin", "FORMATION_RT_PIN": "1", "FORMATION_UID": "5"}
    child_env = parent.child_environ(inherited)
    assert child_env["PATH"] == "/bin" and "FORMATION_UID" not in child_env
    child = load_settings(child_env)
    assert child == parent and child.model_fields_set == parent.model_fields_set
    lease = parent.updated(zenoh_lease_ms=10_000)
    assert load_settings(lease.child_environ({})).zenoh_lease_ms == 10_000
    assert lease.model_fields_set == parent.model_fields_set | {"zenoh_lease_ms"}


def test_the_launcher_gives_its_children_the_run_bus_and_keeps_the_users_settings(
        tmp_path: Path) -> None:
    user = load_settings({"FORMATION_RT_PRIORITY": "off", "FORMATION_ZENOH_LEASE_MS": "2000"})
    launcher = Launcher(load_scenario(PAPER), PAPER, tmp_path / "run", user, clock_mode="virtual")
    launcher.child_changes["pki"] = tmp_path / "pki"
    env = launcher.child_settings(["tcp/127.0.0.1:7001"], "peer").child_environ({"HOME": "/h"})
    assert env == {
        "HOME": "/h", "FORMATION_RT_PRIORITY": "off", "FORMATION_ZENOH_LEASE_MS": "2000",
        "FORMATION_ZENOH_CONNECT": "tcp/127.0.0.1:7001",
        "FORMATION_ZENOH_MODE": "client",  # a virtual-clock run: clients of the router
        "FORMATION_PKI": str(tmp_path / "pki"),
    }


def test_a_command_with_a_bad_variable_exits_2_and_starts_nothing(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("FORMATION_RT_PIN", "maybe")
    for argv in (["car", "--scenario", str(PAPER), "--car", "L"],
                 ["record", "--scenario", str(PAPER), "--run-id", "r", "--out",
                  str(tmp_path / "rec")],
                 ["run", str(PAPER), "--out", str(tmp_path / "run")],
                 ["router", "--listen", "tcp/127.0.0.1:0"], ["settings"]):
        assert main(argv) == 2, argv
        out = capsys.readouterr()
        assert f"formation {argv[0]}: FORMATION_RT_PIN='maybe'" in out.err and not out.out
    assert not (tmp_path / "rec").exists() and not (tmp_path / "run").exists()
    assert main(["settings", "--markdown"]) == 0  # the reference needs no valid environment
    assert capsys.readouterr().out == settings_markdown()


def test_the_process_exit_is_clean(tmp_path: Path) -> None:
    env = {"PATH": "/usr/bin:/bin", "FORMATION_ZENOH_LEASE_MS": "10"}
    res = subprocess.run([sys.executable, "-m", "formation", "run", str(PAPER), "--out",
                          str(tmp_path / "run")], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=120)
    assert res.returncode == 2
    assert "FORMATION_ZENOH_LEASE_MS='10'" in res.stderr and "Traceback" not in res.stderr


def test_the_current_values_say_where_they_come_from(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    for name in VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("FORMATION_RT_PIN", "yes")
    assert main(["settings"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "FORMATION_RT_PIN=true  (environment)" in lines
    assert "FORMATION_VIRTUAL_WAIT_S=30.0  (default)" in lines
    assert len(lines) == len(VARIABLES)


def test_a_car_reports_its_errors_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["car", "--scenario", str(PAPER), "--car", "nobody"]) == 2
    out = capsys.readouterr()
    assert "no car 'nobody'" in out.err and not out.out
    assert main(["record", "--scenario", str(PAPER), "--run-id", "bad id", "--out", "x"]) == 2
    out = capsys.readouterr()
    assert "formation record:" in out.err and not out.out
