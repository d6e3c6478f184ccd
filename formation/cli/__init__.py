"""The ``formation`` command line: one parser (`formation.cli.app`), one handler per command."""

from formation.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
