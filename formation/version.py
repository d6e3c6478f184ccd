"""The project's version, as ``pyproject.toml`` declares it (read from the installed metadata)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    VERSION = version("formation")
except PackageNotFoundError:  # a source tree that was never installed
    VERSION = "0+unknown"
