"""Zenoh session settings for car processes, the launcher and its embedded router.

`BusSettings` is the only place that turns project settings into a `zenoh.Config`. Defaults are
chosen for one host and a real-time control loop (measured with eclipse-zenoh 1.10):

- loopback only: peers and routers listen on ``tcp/127.0.0.1:0`` (an ephemeral port) unless told
  otherwise; a wildcard address (0.0.0.0, [::]) is accepted only when given explicitly;
- multicast scouting off unless explicitly enabled: every link is an explicit endpoint;
- ``lease_ms = 1000`` and ``keep_alive = 4``: a hung peer (SIGSTOP) is noticed in about 0.9 s
  instead of 8 s with Zenoh's default 10 s lease. The hung side's lease counts too, so every
  process of a run must use these settings;
- connect retry 100 ms doubling to 500 ms (Zenoh's default 1, 2, 4 s back-off makes a restarted peer
  wait about 2 s). The retry object is inserted whole: Zenoh rejects ``connect/retry/<field>`` while
  the parent is null;
- ``scouting_delay_ms = 0``: a peer's ``open()`` returns at once (instead of waiting 0.5 s) and
  connects in the background; callers wait for matching subscribers or liveliness instead.

`BusSettings` is a plain model: it reads no environment. The product builds it from its layers
(defaults, the scenario's ``[bus]``, its environment, command-line flags) in
``formation/settings.py``.

Secure profile (`TlsFiles`): every link is ``tls/`` with mutual TLS; the process presents its own
certificate (CN = its identity) and trusts only the run's CA; the router also enforces the
access-control block built by `bus.acl`. A secure session is a client with scouting off, because
direct peer links would bypass the router's access control and multicast is never filtered.
"""

from __future__ import annotations

import ipaddress
import json
import re
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Mode = Literal["peer", "client", "router"]

LEASE_MS_MIN, LEASE_MS_MAX = 100, 600_000  # the accepted transport lease, ms
REAL_TIME_QUEUE_BATCHES = 16  # TX queue depth of the real-time priority (poses), batches
CLIENT_CONNECT_TIMEOUT_MS = 30_000  # a client waits this long for its router (containers start
# in any order); Zenoh's own default makes a client fail at once when no router is up yet

LOOPBACK_EPHEMERAL = "tcp/127.0.0.1:0"

_PROTOCOLS = ("tcp", "udp", "tls", "quic")
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


def validate_endpoint(endpoint: str, field_name: str = "endpoint") -> str:
    """Check one Zenoh endpoint ``<proto>/<host>:<port>`` and return it stripped.

    Parameters
    ----------
    endpoint : str
        For example ``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``, ``tcp/router:7447``.
    field_name : str
        Named in the error message (``connect``, ``listen``, an environment variable).

    Raises
    ------
    ValueError
        On an unknown protocol, a missing or invalid host, or a port outside 0..65535.
    """
    if not isinstance(endpoint, str):
        raise ValueError(f"{field_name}: endpoint must be a string, got {endpoint!r}")
    text = endpoint.strip()
    proto, sep, address = text.partition("/")
    if not sep or proto not in _PROTOCOLS:
        raise ValueError(
            f"{field_name}: endpoint {endpoint!r} must look like '<proto>/<host>:<port>' "
            f"with proto in {_PROTOCOLS}"
        )
    host, sep, port_text = address.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{field_name}: endpoint {endpoint!r} lacks '<host>:<port>'")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ValueError(f"{field_name}: endpoint {endpoint!r} has an invalid port {port_text!r}")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError as exc:
            raise ValueError(
                f"{field_name}: endpoint {endpoint!r} has an invalid IPv6 host"
            ) from exc
    elif not _HOSTNAME.match(host):
        raise ValueError(f"{field_name}: endpoint {endpoint!r} has an invalid host {host!r}")
    return text


def endpoint_is_local(endpoint: str) -> bool:
    """True if `endpoint`'s host is this host's loopback (127.0.0.0/8, ::1, localhost)."""
    host = endpoint.partition("/")[2].rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def split_endpoints(text: str, field_name: str) -> list[str]:
    """Split a comma-separated endpoint list and validate each (`field_name` in errors)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    return [validate_endpoint(p, field_name) for p in parts]


class TlsFiles(BaseModel):
    """The secure profile's files of one process (PEM paths).

    Attributes
    ----------
    root_ca_certificate : the run's CA (``ca.crt``): the only issuer trusted.
    certificate, private_key : this process's certificate (CN = its identity) and key; a router
        presents them to clients (listen) and to other routers (connect), a client to its router.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    root_ca_certificate: str
    certificate: str
    private_key: str


class BusSettings(BaseModel):
    """Settings of one Zenoh session (a car process, the launcher, the embedded router).

    Attributes
    ----------
    mode : "peer" | "client" | "router"
    connect : list of endpoints to connect to (``tcp/127.0.0.1:7447``).
    listen : list of endpoints to listen on; None: ``tcp/127.0.0.1:0`` for a peer or a router (an
        ephemeral loopback port), nothing for a client.
    lease_ms : transport lease (ms); a silent peer is declared gone after it.
    keep_alive : keep-alive messages per lease.
    multicast_scouting : enable UDP multicast discovery (off unless explicitly enabled).
    gossip : gossip scouting (peers learn about each other through a router and connect directly).
    timestamping : stamp published samples with the session's HLC (`sample.timestamp`).
    connect_timeout_ms : `connect/timeout_ms`; None: 30 s for a client (so a container may start
        before its router), Zenoh's default otherwise; -1: block until connected.
    retry_period_init_ms, retry_period_max_ms, retry_period_increase_factor : connect back-off.
    scouting_delay_ms : how long `open()` waits for scouting (0: return at once).
    adminspace : expose the session's admin space (read only); the embedded router uses it to report
        the port it actually bound.
    tls : the secure profile's certificate files (None: plain links). With them every endpoint
        must be ``tls/``, and only TLS links are accepted or opened (mutual TLS, the peer's name
        verified against its certificate).
    access_control : a router's Zenoh ``access_control`` block (`bus.acl.access_control`); None:
        everything allowed. Only a router enforces it.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Mode = "peer"
    connect: list[str] = Field(default_factory=list)
    listen: list[str] | None = None
    lease_ms: int = Field(default=1000, ge=LEASE_MS_MIN, le=LEASE_MS_MAX)
    keep_alive: int = Field(default=4, ge=1, le=100)
    multicast_scouting: bool = False
    gossip: bool = True
    timestamping: bool = True
    connect_timeout_ms: int | None = Field(default=None, ge=-1)
    retry_period_init_ms: int = Field(default=100, ge=1)
    retry_period_max_ms: int = Field(default=500, ge=1)
    retry_period_increase_factor: float = Field(default=2.0, ge=1.0)
    scouting_delay_ms: int | None = Field(default=0, ge=0)
    adminspace: bool = False
    tls: TlsFiles | None = None
    access_control: dict[str, Any] | None = None

    @field_validator("connect", mode="after")
    @classmethod
    def _check_connect(cls, value: list[str]) -> list[str]:
        return [validate_endpoint(e, "connect") for e in value]

    @field_validator("listen", mode="after")
    @classmethod
    def _check_listen(cls, value: list[str] | None) -> list[str] | None:
        if value is None:
            return None
        return [validate_endpoint(e, "listen") for e in value]

    @model_validator(mode="after")
    def _check_consistency(self) -> BusSettings:
        if self.retry_period_max_ms < self.retry_period_init_ms:
            raise ValueError(
                "retry_period_max_ms must be >= retry_period_init_ms "
                f"({self.retry_period_max_ms} < {self.retry_period_init_ms})"
            )
        if self.mode == "client" and not self.connect:
            raise ValueError("connect: a client needs at least one router endpoint")
        if self.mode == "client" and self.listen:
            raise ValueError("listen: a client does not listen; leave listen empty")
        if self.tls is not None:
            for name, endpoints in (("connect", self.connect), ("listen", self.listen or [])):
                plain = [e for e in endpoints if not e.startswith("tls/")]
                if plain:
                    raise ValueError(
                        f"{name}: the secure profile uses tls/ endpoints only, got {plain} "
                        f"(e.g. tls/<router host>:7447)"
                    )
            if self.mode == "peer":
                raise ValueError("mode: the secure profile needs a client (or the router): direct "
                                 "peer links would bypass the router's access control")
            if self.multicast_scouting:
                raise ValueError("multicast_scouting: never filtered by access control; the "
                                 "secure profile needs it off")
        if self.access_control is not None and self.mode != "router":
            raise ValueError("access_control: only a router enforces access control")
        return self

    @property
    def listen_endpoints(self) -> list[str]:
        """The listen endpoints actually used (defaults resolved by mode)."""
        if self.listen is not None:
            return list(self.listen)
        return [] if self.mode == "client" else [LOOPBACK_EPHEMERAL]

    def to_json(self) -> dict[str, Any]:
        """The Zenoh configuration as a JSON-able dict (only the keys this project sets)."""
        connect: dict[str, Any] = {
            "endpoints": list(self.connect),
            "retry": {
                "period_init_ms": self.retry_period_init_ms,
                "period_max_ms": self.retry_period_max_ms,
                "period_increase_factor": self.retry_period_increase_factor,
            },
        }
        timeout = self.connect_timeout_ms
        if timeout is None and self.mode == "client":
            timeout = CLIENT_CONNECT_TIMEOUT_MS
        if timeout is not None:
            connect["timeout_ms"] = timeout
        scouting: dict[str, Any] = {
            "multicast": {"enabled": self.multicast_scouting},
            "gossip": {"enabled": self.gossip},
        }
        if self.scouting_delay_ms is not None:
            scouting["delay"] = self.scouting_delay_ms
        link: dict[str, Any] = {"tx": {
            "lease": self.lease_ms, "keep_alive": self.keep_alive,
            # Poses go out at real-time priority with DROP congestion control: a queue of
            # Zenoh's default 2 batches dropped 8 poses in a row whenever its TX thread stalled
            # 80 ms on a loaded machine; this depth rides such stalls out (late, not lost).
            "queue": {"size": {"real_time": REAL_TIME_QUEUE_BATCHES}},
        }}
        if self.tls is not None:
            link["protocols"] = ["tls"]
            tls: dict[str, Any] = {
                "root_ca_certificate": self.tls.root_ca_certificate,
                "enable_mtls": True,
                "connect_certificate": self.tls.certificate,
                "connect_private_key": self.tls.private_key,
            }
            if self.mode == "router":
                tls["listen_certificate"] = self.tls.certificate
                tls["listen_private_key"] = self.tls.private_key
            link["tls"] = tls
        out: dict[str, Any] = {
            "mode": self.mode,
            "connect": connect,
            "listen": {"endpoints": self.listen_endpoints},
            "scouting": scouting,
            "timestamping": {"enabled": self.timestamping},
            # Zenoh 1.10 moves messages over 3 KB through a shared-memory pool by default; with
            # 21 starved processes (chain20 on the virtual clock) telemetry chunks came out
            # corrupted (undecodable msgpack, a float of 2e-304 in a position column). Copies
            # over loopback cost little at these rates.
            "transport": {"link": link, "shared_memory": {"enabled": False}},
            "adminspace": {"enabled": self.adminspace},
        }
        if self.access_control is not None:
            out["access_control"] = self.access_control
        return out

    def to_zenoh_config(self) -> zenoh.Config:
        """Build the `zenoh.Config` (unset keys keep Zenoh's defaults)."""
        return zenoh.Config.from_json5(json.dumps(self.to_json()))

    def with_connect(self, endpoints: list[str]) -> BusSettings:
        """A copy connecting to `endpoints` (validated)."""
        data = self.model_dump()
        data["connect"] = list(endpoints)
        return type(self).model_validate(data)
