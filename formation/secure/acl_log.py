"""Making the router's access-control denials visible (Zenoh logs its decisions, nothing counts).

Zenoh's access control reports its decisions only as ``trace`` log lines of the target
``zenoh::net::routing::interceptor::access_control``, written by the Rust core straight to file
descriptor 1: ``<zid> on ...+CertCommonName(F1)+... is unauthorized to Put (ingress) on
formation/r/car/L/pose``. Two kinds of lines look alike:

- a *policy* line: when a client first uses a key expression in one direction, the router
  computes (and caches) its decision for every action on it, after a ``caching permissions for
  `<key>``` line; later messages on that declared key are decided from the cache, silently;
- a *message* line: one per message on a key expression that is not cached (a put on a key
  that was never declared).

`DenialCounter` puts a pipe on fd 1 before Zenoh's log is initialised, reads it on a thread, and
passes every other line through unchanged. It logs each (certificate CN, action, key) refused on
first use once (puts, subscriptions and tokens a client sends), counts the message lines, writes
a summary at most every ``SUMMARY_S`` and on exit, and drops the "authorized" lines, so an
attacker flooding the router costs a counter increment per logged message, never a log line.
The count is a lower bound of the messages dropped: messages on a declared key are refused
without a log line.
"""

from __future__ import annotations

import os
import re
import threading
import time
from collections import Counter
from typing import Any, TextIO

import zenoh

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
LOG_FILTER = f"error,{ACL_TARGET}=trace"
SUMMARY_S = 5.0
POLICY_LINES = 9
"""Decision lines of one policy computation (one per action: put, delete, query, reply,
subscriber, queryable, liveliness token, liveliness query, liveliness subscriber)."""
REPORTED_POLICY = ("Put (ingress)", "Declare/Undeclare Subscriber (ingress)",
                   "Declare/Undeclare Liveliness Token (ingress)")
"""Refused first uses worth a line: the messages the secure profile governs (`bus.acl`)."""
DENIAL_PREFIX = "formation router: ACL denied "
"""Every denial line this module writes starts with it (tests grep for it)."""

_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
_THREAD = re.compile(rb"ThreadId\((\d+)\)")
_CACHING = re.compile(rb"caching permissions for `([^`]*)`")
_DECISION = re.compile(rb"(?P<zid>[0-9a-f]{8,32})(?: on (?P<subject>\S+))? is "
                       rb"(?P<verdict>authorized|unauthorized) to (?P<action>.+?) on (?P<key>\S+)")
_CN = re.compile(rb"CertCommonName\(([^)]*)\)")
Kind = tuple[str, str, str]  # (CN, action, key)


class DenialCounter:
    """Counts access-control denials from Zenoh's log (see the module docstring).

    `start()` must run before any Zenoh session is opened in the process (it initialises Zenoh's
    log); `close()` restores the fd and writes the final summary. `counts` maps (CN, action, key)
    to the number of messages denied.
    """

    def __init__(self, out: TextIO | None = None, fd: int = 1) -> None:
        self.counts: Counter[Kind] = Counter()
        self.refused: set[Kind] = set()
        self._fd = fd
        self._cn: dict[bytes, str] = {}
        self._blocks: dict[bytes, list[Any]] = {}  # thread -> [key, lines left] of a policy
        self._lock = threading.Lock()
        self._saved_fd: int | None = None
        self._out = out
        self._thread: threading.Thread | None = None
        self._last_summary = 0.0
        self._summarised = 0

    def start(self) -> DenialCounter:
        read_fd, write_fd = os.pipe()
        self._saved_fd = os.dup(self._fd)
        os.dup2(write_fd, self._fd)
        os.close(write_fd)
        self._thread = threading.Thread(target=self._pump, args=(read_fd,), daemon=True,
                                        name="acl-denials")
        self._thread.start()
        zenoh.init_log_from_env_or(LOG_FILTER)
        return self

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def _write(self, text: str) -> None:
        if self._out is not None:
            self._out.write(text)
            self._out.flush()
        elif self._saved_fd is not None:
            os.write(self._saved_fd, text.encode())

    def _pump(self, read_fd: int) -> None:
        tail = b""
        while True:
            chunk = os.read(read_fd, 1 << 16)
            if not chunk:
                break
            *lines, tail = (tail + chunk).split(b"\n")
            passthrough = []
            for line in lines:
                if b"access_control" not in line:
                    passthrough.append(line)
                elif self._blocks or b"unauthorized" in line or b"caching" in line:
                    try:
                        self._acl_line(_ANSI.sub(b"", line))
                    except Exception:  # noqa: BLE001 - a log line must never stop the pump
                        pass
                # else: an "authorized" decision outside a policy computation: dropped
            if passthrough and self._saved_fd is not None:
                os.write(self._saved_fd, b"\n".join(passthrough) + b"\n")
        os.close(read_fd)

    def _acl_line(self, line: bytes) -> None:
        thread = _THREAD.search(line)
        tid = thread.group(1) if thread else b""
        caching = _CACHING.search(line)
        if caching is not None:
            self._blocks[tid] = [caching.group(1), POLICY_LINES]
            return
        m = _DECISION.search(line)
        if m is None:
            return
        zid, key = m.group("zid"), m.group("key")
        if m.group("subject"):
            cn = _CN.search(m.group("subject"))
            if cn is not None:
                self._cn[zid] = cn.group(1).decode(errors="replace")
        block = self._blocks.get(tid)
        policy = block is not None and block[0] == key
        if block is not None:
            block[1] -= 1
            if not policy or block[1] <= 0:
                del self._blocks[tid]
        if m.group("verdict") != b"unauthorized":
            return
        action = m.group("action").decode(errors="replace")
        kind = (self._cn.get(zid, "?"), action, key.decode(errors="replace"))
        if policy:
            if action in REPORTED_POLICY and kind not in self.refused:
                self.refused.add(kind)
                self._write(f"{DENIAL_PREFIX}CN={kind[0]} may not {action} on {kind[2]}\n")
            return
        with self._lock:
            self.counts[kind] += 1
            first = self.counts[kind] == 1
        if first:
            self._write(f"{DENIAL_PREFIX}CN={kind[0]} {action} on {kind[2]} "
                        f"(first message; further ones counted)\n")
        self._maybe_summary()

    def _maybe_summary(self) -> None:
        now = time.monotonic()
        total = self.total
        if total == self._summarised or now - self._last_summary < SUMMARY_S:
            return
        self._last_summary, self._summarised = now, total
        self._write(self.summary() + "\n")

    def summary(self) -> str:
        """One line: the total and the count per (CN, action, key)."""
        with self._lock:
            items = sorted(self.counts.items(), key=lambda kv: -kv[1])
        parts = "; ".join(f"CN={cn} {action} on {key}: {n}" for (cn, action, key), n in items)
        return (f"{DENIAL_PREFIX}{sum(n for _, n in items)} logged message(s) in total, "
                f"{len(self.refused)} refused first use(s)" + (f": {parts}" if parts else ""))

    def close(self) -> None:
        """Restore the fd, drain the pipe and write the final summary."""
        if self._saved_fd is None:
            return
        os.dup2(self._saved_fd, self._fd)  # the pipe's last writer is gone: the pump sees EOF
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._write(self.summary() + "\n")
        os.close(self._saved_fd)
        self._saved_fd = None
