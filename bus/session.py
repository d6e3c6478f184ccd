"""Zenoh sessions that always close, clean shutdown on signals, and the launcher's embedded router.

Topology: peers connected to an embedded router (option (a))
-------------------------------------------------------------
The launcher hosts a Zenoh router inside its own Python process (`EmbeddedRouter`: mode "router",
``tcp/127.0.0.1:<ephemeral>``, scouting off) and every car process opens a *peer* session that
connects to that one endpoint. Each peer also listens on its own ephemeral loopback port; gossip
through the router tells the peers about each other and they connect directly, so pose samples go
peer to peer and the router is a rendezvous, not a relay. We chose this over (b), pure peer mode
with every car given every other car's endpoint, because:

- a car needs exactly one endpoint, known before any car starts (the router binds port 0 and
  reports the port it got, read back from its admin space: no port-picking race);
- a restarted car gets a new ephemeral port and is found again through the router; in (b) its
  port would have to be fixed in advance and known by all others;
- the latency is the same. Measured by ``bench/bench_bus.py --only topology`` on this 2-vCPU
  host (two processes each publishing 100 Hz to the other, bare put/callback path, 5 runs of 3 s,
  median of per-run p50 one-way latency):
  a) peers via embedded router: A->B 0.177 ms, B->A 0.208 ms;
  b) pure peers, B given A's endpoint: A->B 0.181 ms, B->A 0.174 ms;
  the differences are within the run-to-run range (0.04-0.06 ms): after gossip the data path is
  the direct peer link in both cases.
Docker or multi-host deployments point ``FORMATION_ZENOH_CONNECT`` at a ``zenohd`` router instead;
a protected deployment (access control) uses clients behind the router.

Shutdown
--------
A session left open with a callback subscriber hangs the interpreter at exit. `open_session` closes
on every path; `install_signal_handlers` turns SIGINT/SIGTERM into a `StopFlag` that a main loop
checks, so a signalled process leaves its loop, closes its sessions and exits with code 0.
"""

from __future__ import annotations

import json
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from types import FrameType
from typing import Any

import zenoh

from bus.closing import Closing
from bus.config import BusSettings, validate_endpoint


@contextmanager
def open_session(settings: BusSettings) -> Iterator[zenoh.Session]:
    """Open a Zenoh session from `settings`; close it when the block ends, normally or not."""
    session = zenoh.open(settings.to_zenoh_config())
    try:
        yield session
    finally:
        close_quietly(session)


def close_quietly(session: zenoh.Session) -> None:
    """Close `session` if it is open; never raises (used on error paths)."""
    try:
        if not session.is_closed():
            session.close()  # type: ignore[no-untyped-call]  # zenoh's stub leaves it untyped
    except Exception:  # noqa: BLE001 - closing on an error path must not mask the error
        pass


class StopRequested(Exception):
    """Raised by `StopFlag.check()` once a stop was requested (a signal or `set()`)."""


class StopFlag:
    """A thread-safe flag a main loop polls; set by a signal handler or by another thread.

    Attributes
    ----------
    signum : the signal number that set it, or None.
    """

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signum: int | None = None

    def set(self, signum: int | None = None) -> None:
        """Request a stop."""
        if self.signum is None:
            self.signum = signum
        self._event.set()

    def is_set(self) -> bool:
        """True once a stop was requested."""
        return self._event.is_set()

    def __bool__(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Sleep until a stop is requested or `timeout_s` (s) passes; True if stopped.

        The signal handler runs in the main thread during the wait and sets the event, so this is
        an interruptible sleep for a loop's idle time.
        """
        return self._event.wait(timeout_s)

    def check(self) -> None:
        """Raise `StopRequested` if a stop was requested."""
        if self._event.is_set():
            raise StopRequested(f"stop requested (signal {self.signum})")


def install_signal_handlers(
    flag: StopFlag | None = None,
    signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM),
) -> StopFlag:
    """Make SIGINT and SIGTERM set `flag` instead of raising or killing the process.

    Must be called from the main thread. A second signal of the same kind while the flag is already
    set raises KeyboardInterrupt, so a stuck loop can still be interrupted.

    Returns
    -------
    StopFlag
        `flag`, or a new one.
    """
    flag = StopFlag() if flag is None else flag

    def _handler(signum: int, frame: FrameType | None) -> None:
        if flag.is_set() and flag.signum == signum:
            raise KeyboardInterrupt(f"second signal {signum}")
        flag.set(signum)

    for signum in signals:
        signal.signal(signum, _handler)
    return flag


def session_locators(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The endpoints a session actually listens on (ephemeral ports resolved).

    Reads the session's own admin space (``@/<zid>/router`` or ``@/<zid>/peer``), so the session
    must have been opened with ``adminspace=True``. Returns [] if the admin space does not answer.
    """
    zid = str(session.info.zid())
    for reply in session.get(f"@/{zid}/*", timeout=timeout_s):
        if reply.ok is None:
            continue
        key = str(reply.ok.key_expr)
        if not (key.endswith("/router") or key.endswith("/peer")):
            continue
        try:
            info = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        locators = info.get("locators") or []
        return [str(loc) for loc in locators]
    return []


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on `host` a moment ago (racy: prefer binding port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def router_settings(**overrides: Any) -> BusSettings:
    """Settings of an embedded router: loopback ephemeral port, scouting off, admin space on."""
    data: dict[str, Any] = {"mode": "router", "listen": ["tcp/127.0.0.1:0"], "adminspace": True}
    data.update(overrides)
    return BusSettings(**data)


class EmbeddedRouter(Closing):
    """A Zenoh router hosted in this Python process (the launcher's).

    Parameters
    ----------
    settings : router settings; default `router_settings()`. Its listen endpoints may use port 0:
        the bound port is read back from the admin space (or, if the admin space is off, a free port
        is picked first, which is racy).

    Use as a context manager or call `start()` / `close()`. `endpoint` is the loopback endpoint cars
    connect to (``tcp/127.0.0.1:<port>``); `peer_settings()` builds their settings.
    """

    def __init__(self, settings: BusSettings | None = None) -> None:
        self.settings = router_settings() if settings is None else settings
        if self.settings.mode != "router":
            raise ValueError(
                f"mode: an embedded router needs mode 'router', got {self.settings.mode!r}"
            )
        self._session: zenoh.Session | None = None
        self._endpoints: list[str] = []

    def start(self, timeout_s: float = 5.0) -> EmbeddedRouter:
        """Open the router session and resolve its endpoints. Idempotent."""
        if self._session is not None:
            return self
        settings = self.settings
        listen = settings.listen_endpoints
        if not settings.adminspace and any(e.endswith(":0") for e in listen):
            fixed = [e[:-2] + f":{free_tcp_port()}" if e.endswith(":0") else e for e in listen]
            data = settings.model_dump()
            data["listen"] = fixed
            settings = BusSettings.model_validate(data)
        session = zenoh.open(settings.to_zenoh_config())
        try:
            if settings.adminspace:
                deadline = time.monotonic() + timeout_s
                endpoints: list[str] = []
                while not endpoints and time.monotonic() < deadline:
                    endpoints = session_locators(session, timeout_s=1.0)
                if not endpoints:
                    raise RuntimeError("embedded router: the admin space reported no locator")
            else:
                endpoints = list(settings.listen_endpoints)
        except BaseException:
            close_quietly(session)
            raise
        self._endpoints = [validate_endpoint(e, "router locator") for e in endpoints]
        self._session = session
        return self

    @property
    def session(self) -> zenoh.Session:
        """The router's session (for the launcher's own publishers and subscribers)."""
        if self._session is None:
            raise RuntimeError("embedded router not started")
        return self._session

    @property
    def endpoints(self) -> list[str]:
        """Every endpoint the router listens on, ports resolved."""
        if self._session is None:
            raise RuntimeError("embedded router not started")
        return list(self._endpoints)

    @property
    def endpoint(self) -> str:
        """The first loopback TCP endpoint (what cars put in ``FORMATION_ZENOH_CONNECT``)."""
        for e in self.endpoints:
            if e.startswith("tcp/127.0.0.1:"):
                return e
        return self.endpoints[0]

    def peer_settings(self, **overrides: Any) -> BusSettings:
        """Peer settings connecting to this router (loopback ephemeral listen port)."""
        data: dict[str, Any] = {"mode": "peer", "connect": [self.endpoint]}
        data.update(overrides)
        return BusSettings(**data)

    def close(self) -> None:
        """Close the router session. Idempotent."""
        if self._session is not None:
            close_quietly(self._session)
            self._session = None

    def __enter__(self) -> EmbeddedRouter:
        return self.start()


def undeclare_quietly(*entities: Any) -> None:
    """Undeclare Zenoh entities (publishers, subscribers, tokens); None is skipped; never raises.

    For shutdown paths, where the session may already be closing.
    """
    for entity in entities:
        if entity is None:
            continue
        try:
            entity.undeclare()
        except Exception:  # noqa: BLE001 - shutdown must go on
            pass


def wait_until(
    predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.005
) -> bool:
    """Poll `predicate` until it is true or `timeout_s` (s) passes; return its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
