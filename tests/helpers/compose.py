"""Running compose services as local processes, and reading the YAML subset the generator
writes (tests/test_compose.py, tests/test_compose_secure.py)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

BIN = Path(sys.executable).parent
FORMATION = str(BIN / "formation")


def read_yaml(text: str) -> dict[str, Any]:
    """Read the YAML subset `formation.deploy.compose.render_yaml` writes (its module docstring)."""
    lines = [
        (n, raw) for n, raw in enumerate(text.splitlines(), 1)
        if raw.strip() and not raw.lstrip().startswith("#")
    ]
    root: dict[str, Any] = {}
    stack: list[tuple[int, Any]] = [(-1, root)]
    for i, (n, raw) in enumerate(lines):
        if "\t" in raw:
            raise ValueError(f"line {n}: tab in indentation")
        indent = len(raw) - len(raw.lstrip(" "))
        body = raw.strip()
        while stack[-1][0] >= indent:
            stack.pop()
        parent = stack[-1][1]
        if body.startswith("- "):
            if not isinstance(parent, list):
                raise ValueError(f"line {n}: sequence item outside a sequence")
            parent.append(_scalar(body[2:].strip(), n))
            continue
        if not isinstance(parent, dict):
            raise ValueError(f"line {n}: mapping entry inside a sequence")
        if body.startswith('"'):
            end = body.index('":') + 1
            key, rest = json.loads(body[:end]), body[end + 1:]
        else:
            key, sep, rest = body.partition(":")
            if not sep:
                raise ValueError(f"line {n}: expected 'key: value', got {body!r}")
        if key in parent:
            raise ValueError(f"line {n}: duplicate key {key!r}")
        rest = rest.strip()
        if rest:
            parent[key] = _scalar(rest, n)
            continue
        following = lines[i + 1][1] if i + 1 < len(lines) else ""
        child: Any = [] if following.strip().startswith("- ") else {}
        parent[key] = child
        stack.append((indent, child))
    return root


class Proc:
    """A started process in its own process group, stdout/stderr to files, killed by PID."""

    def __init__(self, name: str, argv: list[str], env: Mapping[str, str], logdir: Path,
                 cwd: Path, stdout_pipe: bool = False) -> None:
        self.name = name
        self.argv = argv
        self.err_path = logdir / f"{name}.err"
        self.out_path = logdir / f"{name}.out"
        self._err = self.err_path.open("wb")
        self._out = None if stdout_pipe else self.out_path.open("wb")
        self.popen = subprocess.Popen(
            argv, env=dict(env), cwd=cwd, start_new_session=True,
            stdout=subprocess.PIPE if stdout_pipe else self._out, stderr=self._err,
        )

    def kill(self) -> None:
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.popen.wait(timeout=10)

    def close(self) -> None:
        self.kill()
        if self.popen.stdout is not None:
            self.popen.stdout.close()
        self._err.close()
        if self._out is not None:
            self._out.close()

    def tail(self) -> str:
        self._err.flush()
        text = self.err_path.read_text(errors="replace")
        return f"--- {self.name} stderr (last lines):\n" + "\n".join(text.splitlines()[-15:])


def wait_line(proc: Proc, prefix: str, timeout_s: float) -> str:
    """Read `proc`'s stdout until a line starts with `prefix`; return the rest of it."""
    found: list[str] = []
    assert proc.popen.stdout is not None
    stream = proc.popen.stdout

    def _reader() -> None:
        for raw in stream:
            line = raw.decode(errors="replace").strip()
            if line.startswith(prefix) and not found:
                found.append(line[len(prefix):])

    threading.Thread(target=_reader, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not found and time.monotonic() < deadline and proc.popen.poll() is None:
        time.sleep(0.02)
    if not found:
        raise AssertionError(f"{proc.name}: no {prefix!r} line within {timeout_s} s\n"
                             + proc.tail())
    return found[0]


_INTERP = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def interpolate(text: str, variables: Mapping[str, str]) -> str:
    """Compose's ``${VAR:-default}`` interpolation."""
    return _INTERP.sub(lambda m: variables.get(m.group(1)) or (m.group(2) or ""), text)


def _scalar(text: str, where: int) -> Any:
    if text.startswith(('"', "[")) or text in ("true", "false", "null") or _INT.match(text):
        return json.loads(text)
    if re.match(r"^[A-Za-z0-9_./-][A-Za-z0-9_./:-]*$", text):
        return text
    raise ValueError(f"line {where}: unsupported YAML scalar {text!r}")


_INT = re.compile(r"^-?[0-9]+$")
