"""`formation router`: a Zenoh router hosted in this Python process.

The local stand-in for the ``eclipse/zenoh`` image (``zenohd``) of ``docker-compose.yml``: same
role (cars connect to it as clients), same settings as every other process of a run (multicast
scouting off, ``lease_ms = 1000``, ``keep_alive = 4``; see `bus.config.BusSettings`), no binary
needed. It listens on the given endpoints, prints one line per bound endpoint once they accept
connections, serves until SIGINT or SIGTERM, closes its session and returns 0.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType
from typing import TextIO

import zenoh

from bus.config import BusSettings

log = logging.getLogger("formation.router")

READY_PREFIX = "formation router listening on "
"""Each bound endpoint is printed as ``READY_PREFIX + endpoint`` (tests wait for this line)."""

_ADMIN_TIMEOUT_S = 2.0


def router_settings(listen: Sequence[str]) -> BusSettings:
    """The settings of the hosted router: mode "router", `listen`, scouting off.

    Parameters
    ----------
    listen : endpoints such as ``tcp/127.0.0.1:7447`` (port 0: an ephemeral port).

    Raises
    ------
    ValueError
        On an empty list or an invalid endpoint.
    """
    endpoints = list(listen)
    if not endpoints:
        raise ValueError("listen: the router needs at least one endpoint (tcp/127.0.0.1:7447)")
    return BusSettings(
        mode="router", listen=endpoints, multicast_scouting=False, adminspace=True
    )


def bound_endpoints(session: zenoh.Session, fallback: Sequence[str]) -> list[str]:
    """The locators the router actually listens on, read from its admin space.

    Port 0 in a listen endpoint is resolved to the port the system chose. Returns `fallback` if
    the admin space does not answer within 2 s.
    """
    zid = str(session.info.zid())
    for reply in session.get(f"@/{zid}/router", timeout=_ADMIN_TIMEOUT_S):
        if reply.ok is None:
            continue
        try:
            locators = json.loads(reply.ok.payload.to_string()).get("locators")
        except (ValueError, AttributeError):
            continue
        if isinstance(locators, list) and locators:
            return [str(loc) for loc in locators]
    return list(fallback)


def serve(
    listen: Sequence[str], stop: threading.Event, out: TextIO = sys.stdout
) -> list[str]:
    """Host the router until `stop` is set; return the endpoints it listened on.

    Parameters
    ----------
    listen : endpoints to listen on.
    stop : set it (a signal handler, another thread) to close the router.
    out : where the ``READY_PREFIX + endpoint`` lines go (flushed at once).
    """
    settings = router_settings(listen)
    with zenoh.open(settings.to_zenoh_config()) as session:
        endpoints = bound_endpoints(session, settings.listen_endpoints)
        for endpoint in endpoints:
            out.write(f"{READY_PREFIX}{endpoint}\n")
        out.flush()
        log.info("router %s up on %s", session.info.zid(), ", ".join(endpoints))
        while not stop.wait(0.2):
            pass
        log.info("router closing")
    return endpoints


def cli_router(args: argparse.Namespace) -> int:
    """Entry of ``formation router --listen EP [--listen EP ...]``.

    Parameters
    ----------
    args : ``listen`` (list of endpoints), ``log_level`` (optional, e.g. "info").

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
    stop = threading.Event()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        serve(list(listen or []), stop)
    except ValueError as exc:
        print(f"formation router: {exc}", file=sys.stderr)
        return 2
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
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
