"""`formation compose`: a docker-compose file that runs a scenario's cars as containers.

Layout (one compose project per scenario):

- ``router``: the official ``eclipse/zenoh`` image (``zenohd``), its tag pinned to the installed
  ``eclipse-zenoh`` binding, listening on ``tcp/0.0.0.0:7447`` *inside the compose network* (the
  container's own interface; no port is published on the host), multicast scouting off and the
  same lease as every process of the run (the scenario's ``[bus] lease_ms``, ``keep_alive``).
- ``car-<id>`` (the id in lowercase), one per car: the project image built from
  ``./Dockerfile`` (entrypoint ``formation``), running
  ``formation car --scenario /app/scenarios/<file> --car <id> --run-id RID`` as a Zenoh client
  of ``tcp/router:7447``. The follow wiring comes from the scenario file; it is repeated in the
  labels (``formation.follows``) for the reader only.
- ``recorder``: ``formation record ... --out /app/runs/<name>-compose`` with ``./runs`` mounted on
  ``/app/runs``, so the run directory lands in the checkout's ``runs/``.

Secure variant (``formation compose SCENARIO --secure``, `compose_model(..., secure=True)`): the
``router`` service is ``formation router --pki`` from the project image (mutual TLS on
``tls/0.0.0.0:7447``, the access control derived from the scenario), every process a client of
``tls/router:7447`` with ``--pki /run/secrets``, and each service gets as Docker secrets only
``ca.crt`` and its own ``<identity>.crt`` / ``<identity>.key`` from ``./pki`` (created by
``formation pki init pki --scenario scenarios/<file> --san router``: the clients verify the name
``router``).

The output is deterministic text (no timestamps; services in the scenario's car order), so the
committed ``docker-compose.yml`` can be checked against ``formation compose scenarios/paper.toml``.
The YAML is written by hand in a small subset: block mappings, scalars as JSON strings, and
sequences of scalars as JSON flow lists or ``- item`` block sequences (all valid YAML).
"""

from __future__ import annotations

import importlib.metadata
import json
import re
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from bus.config import REAL_TIME_QUEUE_BATCHES
from formation.scenario.document import load_scenario
from formation.settings import COMPOSE_VARIABLES, env_name
from formation.version import VERSION

ROUTER_IMAGE_REPO = "eclipse/zenoh"
ROUTER_SERVICE = "router"
ROUTER_PORT = 7447
ROUTER_ENDPOINT = f"tcp/{ROUTER_SERVICE}:{ROUTER_PORT}"
"""What the cars connect to: the router service's name resolves on the compose network."""
ROUTER_LISTEN = f"tcp/0.0.0.0:{ROUTER_PORT}"
RECORDER_SERVICE = "recorder"
CAR_SERVICE_PREFIX = "car-"
APP_DIR = "/app"
CONTAINER_SCENARIOS = f"{APP_DIR}/scenarios"
CONTAINER_RUNS = f"{APP_DIR}/runs"
HOST_RUNS = "./runs"
ENTRYPOINT = "formation"
RUN_ID = "${RUN_ID:-compose}"
"""Compose interpolates it: ``RUN_ID=r1 docker compose up`` names the run ``r1``."""
UID_VARIABLE, GID_VARIABLE = COMPOSE_VARIABLES  # the recorder's user, interpolated on the host
LEASE_MS = 1000
KEEP_ALIVE = 4
"""The router's lease when the scenario has no [bus] section (the cars' default, bus.config)."""
SECURE_PORT = 7447
SECURE_ENDPOINT = f"tls/{ROUTER_SERVICE}:{SECURE_PORT}"
SECURE_LISTEN = f"tls/0.0.0.0:{SECURE_PORT}"
SECRETS_DIR = "/run/secrets"
HOST_PKI = "./pki"
MAX_FLOW_LINE = 100
"""A list whose flow form would make a longer line is written as a block sequence."""

_SERVICE_NAME = re.compile(r"^[a-z0-9][a-z0-9_.-]*$")
_PLAIN_KEY = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


class _CarLike(Protocol):
    id: str
    role: str
    follows: str | None


class _ScenarioLike(Protocol):
    @property
    def name(self) -> str: ...

    @property
    def cars(self) -> Sequence[Any]: ...


def zenoh_version() -> str:
    """The installed ``eclipse-zenoh`` version (the router image tag must match it)."""
    return importlib.metadata.version("eclipse-zenoh")


def router_image() -> str:
    """``eclipse/zenoh:<installed binding version>``, e.g. ``eclipse/zenoh:1.10.2``."""
    return f"{ROUTER_IMAGE_REPO}:{zenoh_version()}"


def project_image() -> str:
    """The locally built project image, ``formation:<package version>`` (never pushed)."""
    return f"formation:{VERSION}"


def car_service(car_id: str) -> str:
    """The compose service name of car `car_id`: ``car-<id in lowercase>`` (``F1`` -> ``car-f1``).

    Service names are lowercased because they become DNS names and container names.

    Raises
    ------
    ValueError
        If the name is not a valid compose service name (letters, digits, ``_.-``).
    """
    name = f"{CAR_SERVICE_PREFIX}{car_id.lower()}"
    if not _SERVICE_NAME.match(name):
        raise ValueError(
            f"car id {car_id!r}: compose service names allow lowercase letters, digits and _.- "
            f"only (got service name {name!r})"
        )
    return name


def _project_name(scenario_name: str) -> str:
    slug = re.sub(r"[^a-z0-9_-]+", "-", scenario_name.lower()).strip("-_")
    if not slug:
        raise ValueError(f"scenario name {scenario_name!r} gives an empty compose project name")
    return f"formation-{slug}"


def _bus_environment(secure: bool = False) -> dict[str, str]:
    # An empty LISTEN: a client has no listener, whatever the scenario's [bus] says.
    return {
        env_name("zenoh_mode"): "client",
        env_name("zenoh_connect"): SECURE_ENDPOINT if secure else ROUTER_ENDPOINT,
        env_name("zenoh_listen"): "",
    }


def identity_secrets(identity: str) -> list[str]:
    """The secrets a service of `identity` gets: ``ca.crt``, ``<identity>.crt``, ``.key``."""
    return ["ca.crt", f"{identity}.crt", f"{identity}.key"]


def _secure(service: dict[str, Any], identity: str) -> dict[str, Any]:
    service["command"] = [*service["command"], "--pki", SECRETS_DIR]
    service["secrets"] = identity_secrets(identity)
    return service


def _formation_service(command: list[str], environment: dict[str, str]) -> dict[str, Any]:
    return {
        "image": project_image(),
        "build": {"context": ".", "dockerfile": "Dockerfile"},
        "init": True,
        "entrypoint": [ENTRYPOINT],
        "command": command,
        "environment": environment,
        "depends_on": [ROUTER_SERVICE],
    }


def compose_model(scenario: _ScenarioLike, scenario_file: str,
                  secure: bool = False) -> dict[str, Any]:
    """The compose file as nested dicts and lists (the order of keys is the output order).

    Parameters
    ----------
    scenario : a loaded scenario (`formation.scenario.document.Scenario`): ``name`` and
        ``cars``, each with ``id``, ``role`` ("leader" | "follower") and ``follows`` (predecessor id
        or None).
    scenario_file : the scenario's file name inside the image's ``/app/scenarios/``.
    secure : the secure variant (module docstring).

    Raises
    ------
    ValueError
        On a car id that cannot name a service, or a scenario without cars.
    """
    cars: list[_CarLike] = list(scenario.cars)
    if not cars:
        raise ValueError(f"scenario {scenario.name!r} has no cars")
    if "/" in scenario_file or not scenario_file:
        raise ValueError(f"scenario_file must be a bare file name, got {scenario_file!r}")
    container_scenario = f"{CONTAINER_SCENARIOS}/{scenario_file}"
    bus = getattr(scenario, "bus", None)
    lease_ms = int(getattr(bus, "lease_ms", LEASE_MS))
    keep_alive = int(getattr(bus, "keep_alive", KEEP_ALIVE))
    services: dict[str, Any] = {
        ROUTER_SERVICE: {
            "image": router_image(),
            "init": True,
            "command": [
                "--no-multicast-scouting",
                "-l", ROUTER_LISTEN,
                "--cfg", f"transport/link/tx/lease:{lease_ms}",
                "--cfg", f"transport/link/tx/keep_alive:{keep_alive}",
                "--cfg", f"transport/link/tx/queue/size/real_time:{REAL_TIME_QUEUE_BATCHES}",
                "--cfg", "transport/shared_memory/enabled:false",
            ],
        }
    }
    if secure:
        # lazy: cryptography only for the secure variant
        from formation.secure.pki import RECORDER, ROUTER

        services[ROUTER_SERVICE] = {
            "image": project_image(),
            "build": {"context": ".", "dockerfile": "Dockerfile"},
            "init": True,
            "entrypoint": [ENTRYPOINT],
            "command": ["router", "--listen", SECURE_LISTEN, "--pki", SECRETS_DIR,
                        "--scenario", container_scenario],
            "secrets": identity_secrets(ROUTER),
        }
    for car in cars:
        car_id = str(car.id)
        follows = None if car.follows is None else str(car.follows)
        env = _bus_environment(secure)
        labels = {"formation.car": car_id, "formation.role": str(car.role)}
        if follows is not None:
            labels["formation.follows"] = follows
        service = _formation_service(
            ["car", "--scenario", container_scenario, "--car", car_id, "--run-id", RUN_ID], env
        )
        service["labels"] = labels
        if secure:
            _secure(service, car_id)
        name = car_service(car_id)
        if name in services:
            raise ValueError(f"car id {car_id!r}: service name {name!r} is already taken "
                             "(car ids differ only in case?)")
        services[name] = service
    recorder = _formation_service(
        [
            "record", "--scenario", container_scenario, "--run-id", RUN_ID,
            "--out", f"{CONTAINER_RUNS}/{scenario.name}-compose",
        ],
        _bus_environment(secure),
    )
    recorder["user"] = f"${{{UID_VARIABLE}:-1000}}:${{{GID_VARIABLE}:-1000}}"
    recorder["volumes"] = [f"{HOST_RUNS}:{CONTAINER_RUNS}"]
    if secure:
        _secure(recorder, RECORDER)
    services[RECORDER_SERVICE] = recorder
    model: dict[str, Any] = {"name": _project_name(str(scenario.name)), "services": services}
    if secure:
        names = sorted({s for svc in services.values() for s in svc.get("secrets", [])})
        model["secrets"] = {n: {"file": f"{HOST_PKI}/{n}"} for n in names}
    return model


def _header(scenario_path: str, scenario: _ScenarioLike) -> list[str]:
    cars = ", ".join(
        f"{c.id}" if c.follows is None else f"{c.id}<-{c.follows}" for c in scenario.cars
    )
    wiring = textwrap.wrap(
        f"Scenario {scenario.name!r}, cars (car<-the car it follows): {cars}.",
        width=MAX_FLOW_LINE - 2, break_on_hyphens=False,
    )
    return [
        f"# Generated by `formation compose {scenario_path}`: do not edit by hand, regenerate",
        "# (tests/test_compose.py fails when this file differs from the generator's output).",
        "#",
        *(f"# {line}" for line in wiring),
        f"# Every car is its own container and a Zenoh client of the `{ROUTER_SERVICE}` service",
        f"# ({ROUTER_IMAGE_REPO}, zenohd) at {ROUTER_ENDPOINT} on the compose network. Multicast",
        "# scouting is off: every link is explicit. No port is published on the host.",
        "#",
        "# Run (Docker Compose v2.20 or later; from the checkout's top directory):",
        "#   mkdir -p runs",
        f"#   export RUN_ID=demo {UID_VARIABLE}=$(id -u) {GID_VARIABLE}=$(id -g)",
        "#   docker compose build",
        f"#   docker compose up --detach {ROUTER_SERVICE}   # first: a client car that finds no",
        "#                                       # router at start exits with an error",
        "#   docker compose up --detach",
        f"#   docker compose wait {RECORDER_SERVICE}   # prints the recorder's exit code",
        "#   docker compose logs; docker compose down",
        f"# The run directory is runs/{scenario.name}-compose/ (./runs is mounted); the next run",
        "# overwrites it.",
        f"# The image {project_image()} is built locally from ./Dockerfile; no image is pushed.",
        "# Without Docker, tests/test_compose.py runs the same services as local processes.",
    ]


def _scalar(value: Any) -> str:
    """A bool, int or str, or a list of them, as JSON, which YAML 1.2 reads as the same value."""
    items = value if isinstance(value, list | tuple) else [value]
    if not all(isinstance(v, bool | int | str) for v in items):
        raise ValueError(f"cannot write {type(value).__name__} value {value!r} as a YAML scalar")
    return json.dumps(value)


def _key(key: str) -> str:
    return key if _PLAIN_KEY.match(key) else json.dumps(key)


def render_yaml(model: Mapping[str, Any], header: Sequence[str] = (), indent: int = 2) -> str:
    """Write nested mappings as block YAML; scalars and scalar lists as JSON (valid YAML).

    A list is a JSON flow sequence on its key's line, or a block sequence (``- item`` lines)
    when that line would exceed `MAX_FLOW_LINE` characters.

    Parameters
    ----------
    model : str keys; values are mappings (block), lists of scalars (flow), str, int or bool.
    header : comment lines written first (each must start with ``#``).
    """
    lines: list[str] = []
    for line in header:
        if not line.startswith("#"):
            raise ValueError(f"header lines must be comments, got {line!r}")
        lines.append(line)

    def _emit(mapping: Mapping[str, Any], depth: int) -> None:
        pad = " " * (indent * depth)
        for key, value in mapping.items():
            if isinstance(value, Mapping):
                if not value:
                    raise ValueError(f"empty mapping under {key!r}")
                lines.append(f"{pad}{_key(key)}:")
                _emit(value, depth + 1)
                continue
            line = f"{pad}{_key(key)}: {_scalar(value)}"
            if isinstance(value, list | tuple) and value and len(line) > MAX_FLOW_LINE:
                lines.append(f"{pad}{_key(key)}:")
                lines.extend(f"{pad}  - {_scalar(v)}" for v in value)
            else:
                lines.append(line)

    _emit(model, 0)
    return "\n".join(lines) + "\n"


def _secure_header(scenario_path: str, plain: list[str]) -> list[str]:
    """The plain header with the router lines replaced by the secure variant's."""
    first = plain.index(next(h for h in plain if h.startswith("# Every car is its own")))
    last = plain.index(next(h for h in plain if "No port is published" in h))
    return [
        plain[0].replace("`formation compose ", "`formation compose --secure "),
        *plain[1:first],
        "# Secure variant: every car is its own container and a Zenoh client of the",
        f"# `{ROUTER_SERVICE}` service (`formation router --pki` from the project image) at",
        f"# {SECURE_ENDPOINT}: mutual TLS, access control by certificate CN, multicast off, no",
        "# port published on the host. Each service mounts only ca.crt and its own certificate",
        f"# and key from {HOST_PKI} as secrets. Create them first, naming the router's DNS name:",
        f"#   formation pki init pki --scenario {scenario_path} --san {ROUTER_SERVICE}",
        *plain[last + 1:],
    ]


def compose_for(scenario_path: str | Path, secure: bool = False) -> str:
    """The docker-compose YAML for the scenario file at `scenario_path`.

    The file must be one of the checkout's ``scenarios/``: the image carries that directory at
    ``/app/scenarios`` and the services refer to the file by its name there.
    """

    path = Path(scenario_path)
    scenario = load_scenario(path)
    model = compose_model(scenario, path.name, secure=secure)
    header = _header(f"scenarios/{path.name}", scenario)
    if secure:
        header = _secure_header(f"scenarios/{path.name}", header)
    return render_yaml(model, header)


