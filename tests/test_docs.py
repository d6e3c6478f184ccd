"""The documentation agrees with the code it describes.

- README.md's exit-code table is `formation.exit_codes` (every code, its name and its meaning);
- README.md's command table names every `formation` subcommand of the parser, and only options
  that subcommand has;
- README.md lists every dependency of pyproject.toml's [project];
- the option reference in docs/scenarios.md is what ``python -m formation.scenario.reference``
  prints;
- the column reference in docs/run-directory.md is what ``python -m formation.rundir.meta``
  prints, and its reading lines (pandas, polars, DuckDB) run on a real run directory;
- every relative link of the documentation resolves inside the repository, and no document
  names a path outside it;
- README.md's Python example runs.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from formation.cli.app import build_parser
from formation.exit_codes import MEANINGS, ExitCode
from formation.scenario import reference

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
CHANGELOG = ROOT / "CHANGELOG.md"


def _section(text: str, heading: str) -> str:
    """The body of the ``## heading`` section of a markdown text."""
    match = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert match is not None, f"README.md has no '## {heading}' section"
    return match.group(1)


def _table_rows(section: str) -> list[list[str]]:
    """The cells of a markdown table's body rows (header and rule left out); ``\\|`` kept."""
    rows = []
    for line in section.splitlines():
        if not line.startswith("|") or set(line) <= set("|-: "):
            continue
        cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        rows.append(cells)
    return rows[1:]  # the header


# --------------------------------------------------------------------------- exit codes
def test_readme_exit_codes_are_the_enum() -> None:
    rows = _table_rows(_section(README.read_text(encoding="utf-8"), "Exit codes"))
    documented = {int(code): (name.strip("`"), meaning) for code, name, meaning in rows}
    expected = {int(c): (c.name, MEANINGS[c]) for c in ExitCode}
    assert documented == expected
    assert len(rows) == len(documented), "a code is listed twice"


# --------------------------------------------------------------------------- commands
def _leaf_parsers(
    parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
) -> dict[str, argparse.ArgumentParser]:
    """'run', 'scenario check', ... -> the parser of that subcommand."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return {" ".join(prefix): parser}
    out: dict[str, argparse.ArgumentParser] = {}
    for name, sub in subs[0].choices.items():
        out.update(_leaf_parsers(sub, (*prefix, name)))
    return out


def _readme_commands() -> dict[str, str]:
    """Subcommand -> its synopsis, from README.md's command table."""
    out: dict[str, str] = {}
    for cells in _table_rows(_section(README.read_text(encoding="utf-8"), "Commands")):
        synopsis = cells[0].strip("`")
        words = synopsis.split()
        assert words[0] == "formation", synopsis
        command = " ".join(w for w in _leading_words(words[1:]))
        assert command not in out, f"{command!r} is listed twice"
        out[command] = synopsis
    return out


def _leading_words(words: list[str]) -> list[str]:
    out = []
    for w in words:
        if not re.fullmatch(r"[a-z][a-z-]*", w):
            break
        out.append(w)
    return out


def test_readme_lists_every_subcommand() -> None:
    assert set(_readme_commands()) == set(_leaf_parsers(build_parser()))


def test_readme_command_options_exist() -> None:
    parsers = _leaf_parsers(build_parser())
    for command, synopsis in _readme_commands().items():
        known = {s for a in parsers[command]._actions for s in a.option_strings}
        named = set(re.findall(r"(?<![\w-])(--?[a-z][a-z0-9-]*)", synopsis))
        assert named <= known, f"formation {command}: no option {sorted(named - known)}"


# --------------------------------------------------------------------------- dependencies
def test_readme_lists_every_dependency() -> None:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    names = [re.match(r"[A-Za-z0-9_.-]+", d).group(0)  # type: ignore[union-attr]
             for d in pyproject["project"]["dependencies"]]
    listed = _section(README.read_text(encoding="utf-8"), "Layout and dependencies")
    missing = [n for n in names if f"`{n}`" not in listed]
    assert not missing, f"README.md does not list {missing}"


# --------------------------------------------------------------------------- scenarios.md
def test_scenario_option_reference_is_current() -> None:
    text = (ROOT / "docs" / "scenarios.md").read_text(encoding="utf-8")
    current = reference.generated_part(text)
    assert current is not None, "docs/scenarios.md lost its option-reference markers"
    assert current == reference.render(), (
        "docs/scenarios.md's option reference is out of date: run "
        "`python -m formation.scenario.reference --update docs/scenarios.md`"
    )


def test_reference_splice_round_trip() -> None:
    text = f"intro\n\n{reference.BEGIN}\nold\n{reference.END}\nend\n"
    new = reference.spliced(text, "new\n")
    assert reference.generated_part(new) == "new\n"
    assert new.startswith("intro\n\n") and new.endswith(f"{reference.END}\nend\n")


def test_reference_names_every_car_option() -> None:
    from agents import config as ac

    text = reference.render()
    for table, cls in ac.CAR_TABLES.items():
        section = text.split(f"### `[cars.{table}]`", 1)[1].split("\n### ", 1)[0]
        for name in ac.options_of(cls):
            assert f"| `{name}` |" in section, f"[cars.{table}] {name}"


# --------------------------------------------------------------------------- run-directory.md
RUN_DOC = ROOT / "docs" / "run-directory.md"


def test_column_reference_is_current() -> None:
    from formation.rundir import meta

    current = reference.generated_part(RUN_DOC.read_text(encoding="utf-8"), meta.DOC_BEGIN,
                                       meta.DOC_END)
    assert current is not None, "docs/run-directory.md lost its column-reference markers"
    assert current == meta.columns_markdown(), (
        "docs/run-directory.md's column reference is out of date: run "
        "`python -m formation.rundir.meta --update docs/run-directory.md`")


def test_reading_lines_run_on_a_run_directory(tmp_path: Path) -> None:
    import duckdb
    import pandas
    import polars

    from formation.cli.app import main

    block = re.search(r"<!-- reading:run -->\n```python\n(.*?)^```",
                      RUN_DOC.read_text(encoding="utf-8"), re.S | re.M)
    assert block is not None, "docs/run-directory.md has no reading block"
    lines = block.group(1).splitlines()
    assert [line.split(".")[0] for line in lines] == ["pandas", "polars", "duckdb"]
    run = tmp_path / "run"
    assert main(["run", str(ROOT / "scenarios" / "paper.toml"), "--inprocess", "--duration",
                 "31", "--out", str(run), "--quiet"]) == 0
    scope = {"pandas": pandas, "polars": polars, "duckdb": duckdb, "run": str(run)}
    frame, both, result = (eval(line, scope) for line in lines)  # noqa: S307 - our own docs
    assert len(frame) == 31000 and "x_m" in frame.columns
    assert both.height == 62000 and both["file"].n_unique() == 2
    assert result[0][0] > 0


# --------------------------------------------------------------------------- links
_LINK = re.compile(r"\]\(([^)\s]+)\)")
_OUTSIDE = re.compile(r"(?<![\w.])(?:\.\./|/work/|/home/|shared/design)")


@pytest.mark.parametrize("doc", [README, CHANGELOG, *DOCS], ids=lambda p: p.name)
def test_links_resolve_inside_the_repository(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    for target in _LINK.findall(text):
        if re.match(r"[a-z]+://", target) or target.startswith("#"):
            continue
        path = (doc.parent / target.split("#", 1)[0]).resolve()
        assert path.is_relative_to(ROOT), f"{doc.name}: {target} is outside the repository"
        assert path.exists(), f"{doc.name}: {target} does not exist"
    assert not _OUTSIDE.findall(text), f"{doc.name} names a path outside the repository"


# --------------------------------------------------------------------------- the example
def test_readme_python_example_runs(tmp_path: Path) -> None:
    block = re.search(r"^```python\n(.*?)^```", README.read_text(encoding="utf-8"), re.S | re.M)
    assert block is not None, "README.md has no python example"
    code = block.group(1)
    assert len(code.splitlines()) == 5
    (tmp_path / "scenarios").symlink_to(ROOT / "scenarios")
    env = {**os.environ, "MPLBACKEND": "Agg"}
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert "<formation.Run" in done.stdout
