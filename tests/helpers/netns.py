"""Network namespaces as hosts, for multi-host tests on one machine (root only).

`Hosts` creates one namespace per host plus a hub namespace that holds a bridge; each host is
joined to the bridge by a veth pair and gets ``10.211.0.<n>/24``. Nothing touches the machine's
own interfaces or namespaces: the bridge lives inside the hub namespace, every name carries the
creating process's PID (two test runs never collide), and `close()` deletes every namespace
(which removes their veths and the bridge) on every path.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence

SUBNET = "10.211.0"


def unavailable_reason() -> str | None:
    """Why namespaces cannot be created here, or None if they can."""
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs this test as root)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) to create network namespaces"
    probe = f"fm-probe-{os.getpid()}"
    try:
        r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True,
                           timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"`ip netns add` failed: {exc}"
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10)
    return None


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = ["ip", *(["-n", ns] if ns else []), *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip()}")


class Hosts:
    """Namespaces ``fm<pid>-<name>`` joined by a bridge in ``fm<pid>-hub``.

    Parameters
    ----------
    names : host names; host i gets the address ``10.211.0.<i + 1>``.
    """

    def __init__(self, names: Sequence[str]) -> None:
        tag = f"fm{os.getpid()}"
        self.hub = f"{tag}-hub"
        self.ns = {name: f"{tag}-{name}" for name in names}
        self.addr = {name: f"{SUBNET}.{i + 1}" for i, name in enumerate(names)}
        self._created: list[str] = []

    def __enter__(self) -> Hosts:
        try:
            self._create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _add_ns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self._created.append(ns)
        _ip("link", "set", "lo", "up", ns=ns)

    def _create(self) -> None:
        self._add_ns(self.hub)
        _ip("link", "add", "br0", "type", "bridge", ns=self.hub)
        _ip("link", "set", "br0", "up", ns=self.hub)
        for i, (name, ns) in enumerate(self.ns.items()):
            self._add_ns(ns)
            # Created inside the host namespace, the peer end moved into the hub at once: no
            # interface ever appears in the machine's own namespace.
            _ip("link", "add", "eth0", "type", "veth", "peer", "name", f"v{i}", "netns",
                self.hub, ns=ns)
            _ip("addr", "add", f"{self.addr[name]}/24", "dev", "eth0", ns=ns)
            _ip("link", "set", "eth0", "up", ns=ns)
            _ip("link", "set", f"v{i}", "master", "br0", ns=self.hub)
            _ip("link", "set", f"v{i}", "up", ns=self.hub)

    def cmd(self, name: str, argv: Sequence[str]) -> list[str]:
        """`argv` run inside host `name`'s namespace."""
        return ["ip", "netns", "exec", self.ns[name], *argv]

    def close(self) -> None:
        """Delete every namespace this object created (their links go with them)."""
        for ns in reversed(self._created):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        self._created.clear()
