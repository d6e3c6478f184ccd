"""The product: scenario files, car processes, launcher, recorder, run directories, CLI.

The Python API for notebooks (``formation/api.py``), imported on first use so that the command
line stays quick to start::

    formation.load_scenario(path, **overrides) -> Scenario
    formation.run(scenario, clock="inprocess" | "real" | "virtual", ...) -> RunResult
    formation.open_run(dir) / formation.load_run(dir) -> Run   (tables as Arrow, metrics)
    formation.open_sweep(dir) -> SweepResult                  (results table, runs)
"""

from typing import Any

from formation.version import VERSION as __version__

_API = ("load_scenario", "run", "open_run", "load_run", "open_sweep", "Run", "RunResult",
        "SweepResult")
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        # lazy: `import formation` stays light; the API loads on first use
        from formation import api

        return getattr(api, name)
    raise AttributeError(f"module 'formation' has no attribute {name!r}")
