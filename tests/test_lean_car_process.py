"""A car process loads no table library, no figures, no MCAP and no cryptography.

The modules a ``formation car`` process imports to start (the command line, its handler, the
car process, a scenario loaded and its car built) are imported in a fresh interpreter, which
prints ``sys.modules``; none of the heavy packages may be among them. The same check on the
recorder's modules shows that the test sees them when they are loaded.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("pyarrow", "matplotlib", "mcap", "foxglove", "pandas", "scipy", "cryptography")

CAR = """
import json, sys
from formation.cli.app import build_parser
import formation.cli.processes
import formation.process.car
from agents.car import Car
from agents.plant import sensor_rng
from agents.harness import resolve_initial_states
from formation.scenario.document import load_scenario
scn = load_scenario(sys.argv[1])
cfg = resolve_initial_states(scn.to_sim_config())
build_parser()
Car(cfg.cars[1], None, sensor_rng(cfg, cfg.cars[1].car_id))
print(json.dumps(sorted(sys.modules)))
"""

RECORDER = """
import json, sys
import formation.process.recorder
print(json.dumps(sorted(sys.modules)))
"""


def _modules(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code, str(ROOT / "scenarios" / "paper.toml")],
        capture_output=True, text=True, check=True, cwd=ROOT, timeout=60,
    ).stdout
    return set(json.loads(out.splitlines()[-1]))


def _heavy(modules: set[str]) -> list[str]:
    return sorted(h for h in HEAVY if any(m == h or m.startswith(h + ".") for m in modules))


def test_car_process_loads_no_heavy_package() -> None:
    modules = _modules(CAR)
    assert "formation.process.car" in modules and "zenoh" in modules
    assert _heavy(modules) == []


def test_the_recorder_loads_the_table_library() -> None:
    assert "pyarrow" in _heavy(_modules(RECORDER))
