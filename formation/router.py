"""`formation router`: a Zenoh router hosted in this Python process.

The local stand-in for the ``eclipse/zenoh`` image (``zenohd``) of ``docker-compose.yml``: same
role (cars connect to it as clients), same settings as every other process of a run (multicast
scouting off, ``lease_ms = 1000``, ``keep_alive = 4``; see `bus.config.BusSettings`), no binary
needed. It listens on the given endpoints, prints one line per bound endpoint once they accept
connections, serves until SIGINT or SIGTERM, closes its session and returns 0.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import TextIO

from bus.config import BusSettings
from bus.session import EmbeddedRouter, StopFlag, install_signal_handlers
from bus.session import router_settings as _bus_router_settings

log = logging.getLogger("formation.router")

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


def serve(listen: Sequence[str], stop: StopFlag, out: TextIO = sys.stdout) -> list[str]:
    """Host the router until `stop` is set; return the endpoints it listened on.

    Parameters
    ----------
    listen : endpoints to listen on.
    stop : set it (a signal handler, another thread) to close the router.
    out : where the ``READY_PREFIX + endpoint`` lines go (flushed at once, after the listeners
        are bound).
    """
    with EmbeddedRouter(router_settings(listen)) as router:
        endpoints = router.endpoints
        for endpoint in endpoints:
            out.write(f"{READY_PREFIX}{endpoint}\n")
        out.flush()
        log.info("router up on %s", ", ".join(endpoints))
        while not stop.wait(0.2):
            pass
        log.info("router closing (signal %s)", stop.signum)
    return endpoints


def cli_router(args: argparse.Namespace) -> int:
    """Entry of ``formation router --listen EP [--listen EP ...]``.

    Parameters
    ----------
    args : ``listen`` (list of endpoints, or one string), ``log_level`` (optional, e.g. "info").

    Returns
    -------
    int
        0 after a SIGINT or SIGTERM closed the router; 2 on invalid endpoints.
    """
    level = str(getattr(args, "log_level", None) or "warning").upper()
    logging.basicConfig(level=getattr(logging, level, logging.WARNING),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    listen = args.listen
    if isinstance(listen, str):
        listen = [listen]
    stop = install_signal_handlers()
    try:
        serve(list(listen or []), stop)
    except ValueError as exc:
        print(f"formation router: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m formation.router --listen EP`` (same as ``formation router``)."""
    parser = argparse.ArgumentParser(prog="formation router", description=__doc__)
    parser.add_argument("--listen", action="append", required=True,
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--log-level", default="warning")
    return cli_router(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
