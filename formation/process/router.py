"""`formation router`: a Zenoh router hosted in this Python process.

The local stand-in for the ``eclipse/zenoh`` image (``zenohd``) of ``docker-compose.yml``: same
role (cars connect to it as clients), same settings as every other process of a run (multicast
scouting off, ``lease_ms = 1000``, ``keep_alive = 4``; see `bus.config.BusSettings`), no binary
needed. It listens on the given endpoints, prints one line per bound endpoint once they accept
connections, serves until SIGINT or SIGTERM, closes its session and returns 0.

Secure profile: ``formation router --listen tls/<host>:7447 --pki DIR --scenario FILE`` presents
``DIR/router.crt``, accepts only clients with a certificate of ``DIR/ca.crt`` (mutual TLS, no
plain tcp listener), and enforces the access control derived from the scenario's follow graph
(`formation.secure.profile.router_access_control`). Every denied message is counted by certificate
CN, action and key (`formation.secure.acl_log`): the first of each kind is logged at once, a summary
at most every 5 s and on exit, on stdout. Zenoh reports these decisions only in its trace log, one
line per routed message, which costs latency (bench/bench_tls.py); ``--no-log-denials`` turns it
off.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from typing import TextIO

from bus.config import BusSettings
from bus.session import EmbeddedRouter, StopFlag
from bus.session import router_settings as _bus_router_settings

log = logging.getLogger("formation.process.router")

READY_PREFIX = "formation router listening on "
"""Each bound endpoint is printed as ``READY_PREFIX + endpoint`` (tests wait for this line)."""


def router_settings(listen: Sequence[str]) -> BusSettings:
    """The settings of the hosted router: mode "router", `listen`, scouting off, admin space on.

    Parameters
    ----------
    listen : endpoints such as ``tcp/127.0.0.1:7447`` (port 0: an ephemeral port, resolved from
        the admin space).

    Raises
    ------
    ValueError
        On an empty list or an invalid endpoint.
    """
    endpoints = list(listen)
    if not endpoints:
        raise ValueError("listen: the router needs at least one endpoint (tcp/127.0.0.1:7447)")
    return _bus_router_settings(listen=endpoints, multicast_scouting=False)


def serve(listen: Sequence[str], stop: StopFlag, out: TextIO = sys.stdout,
          settings: BusSettings | None = None) -> list[str]:
    """Host the router until `stop` is set; return the endpoints it listened on.

    Parameters
    ----------
    listen : endpoints to listen on.
    stop : set it (a signal handler, another thread) to close the router.
    out : where the ``READY_PREFIX + endpoint`` lines go (flushed at once, after the listeners
        are bound).
    settings : the router's settings (default: `router_settings(listen)`).
    """
    with EmbeddedRouter(router_settings(listen) if settings is None else settings) as router:
        endpoints = router.endpoints
        for endpoint in endpoints:
            out.write(f"{READY_PREFIX}{endpoint}\n")
        out.flush()
        log.info("router up on %s", ", ".join(endpoints))
        while not stop.wait(0.2):
            pass
        log.info("router closing (signal %s)", stop.signum)
    return endpoints
