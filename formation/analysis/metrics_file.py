"""``metrics.json`` on disk: written from its model, read back into it.

Only this module turns the file into a `formation.analysis.metrics_model.Metrics` and back.
A file of another schema version (an older formation wrote version 1, a dict without a model) is
refused with `MetricsFileError` naming the file, its version and the one this version reads: the
fields changed meaning and layout, so reading it leniently would give wrong answers quietly. The
tables of such a run directory stay readable (``formation.open_run``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from formation.analysis.metrics_model import SCHEMA_VERSION, Metrics
from formation.rundir.directory import METRICS_FILE, RunDirectory


class MetricsFileError(ValueError):
    """``metrics.json`` is not a file this version reads; the message names the file and the
    field."""


def _path(path: str | Path | RunDirectory) -> Path:
    if isinstance(path, RunDirectory):
        return path.metrics_path
    p = Path(path)
    return p / METRICS_FILE if p.is_dir() else p


def parse_metrics(data: Any, source: str = METRICS_FILE) -> Metrics:
    """The model of a parsed ``metrics.json`` document; ``source`` names it in errors.

    Raises
    ------
    MetricsFileError
        Another schema version, or a field missing, unknown or of the wrong type (each named
        by its path, e.g. ``cars.F1.rms_error_m``).
    """
    if not isinstance(data, dict):
        raise MetricsFileError(f"{source}: expected a JSON object, got {type(data).__name__}")
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise MetricsFileError(
            f"{source}: schema_version {version!r}, but this version of formation reads "
            f"schema_version {SCHEMA_VERSION} only (the file was written by "
            f"{'an older' if isinstance(version, int) and version < SCHEMA_VERSION else 'another'}"
            " formation; its fields differ). The run's tables are still readable "
            "(formation.open_run); run the scenario again for a new metrics.json")
    try:  # strict, on the JSON text: what the JSON Schema refuses, the model refuses too
        return Metrics.model_validate_json(json.dumps(data), strict=True)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(top level)'}: {e['msg']}"
            for e in exc.errors())
        raise MetricsFileError(f"{source}: {problems}") from None


def read_metrics(path: str | Path | RunDirectory) -> Metrics | None:
    """``metrics.json`` of a run directory (or the file itself) as its model; None if absent.

    Raises
    ------
    MetricsFileError
        Not JSON, another schema version, or a field that does not fit the model.
    """
    p = _path(path)
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise MetricsFileError(f"{p}: not JSON ({exc})") from None
    return parse_metrics(data, str(p))


def load_metrics(path: str | Path | RunDirectory) -> Metrics:
    """As :func:`read_metrics`, but a missing file is an error (FileNotFoundError)."""
    m = read_metrics(path)
    if m is None:
        raise FileNotFoundError(f"{_path(path)}: no such file")
    return m


def write_metrics(run: RunDirectory, metrics: Metrics) -> None:
    """Write ``metrics.json`` from its model (atomically; null where a value is undefined)."""
    run.write_metrics(metrics.model_dump(mode="json"))


__all__ = ["MetricsFileError", "load_metrics", "parse_metrics", "read_metrics", "write_metrics"]
