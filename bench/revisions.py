"""Run this checkout's benchmark code against another revision of the product, side by side.

``checkout(rev)`` lays revision ``rev`` of this repository out in a temporary git worktree
(removed at exit); ``run_script(script, root, args)`` runs a benchmark *file* of this checkout
in a fresh interpreter whose ``agents``, ``bus``, ``formation`` and ``linklog`` are the ones
under ``root`` (``PYTHONPATH``, working directory ``root``). A script run this way imports
nothing from ``bench`` (the old revision may lack it), so a benchmark added today measures
yesterday's code with the same code of its own. ``--before REV`` in the benchmarks uses these.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def checkout(rev: str) -> Path:
    """A detached worktree of ``rev`` (any git revision name) in a temporary directory."""
    where = Path(tempfile.mkdtemp(prefix="bench-rev-")) / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet",
                    str(where), rev], check=True)
    atexit.register(subprocess.run, ["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                     str(where)], check=False)
    return where


def run_script(script: Path, root: Path, args: list[str], timeout_s: float | None = None
               ) -> subprocess.CompletedProcess[str]:
    """Run ``python script args`` with the product code of ``root``; its output as text."""
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([sys.executable, str(script), *args], cwd=root, env=env, text=True,
                          capture_output=True, check=True, timeout=timeout_s)


__all__ = ["ROOT", "checkout", "run_script"]
