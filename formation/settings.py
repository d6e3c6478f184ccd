"""The runtime settings of every formation process: the ``FORMATION_*`` environment, typed.

One model, `Settings`, declares every variable the product reads, with its type, default, range
and meaning; ``docs/settings.md`` is generated from it (``formation settings --markdown``). A
process reads its environment once, at its entry point (`load_settings`, called by the handlers
of the ``formation`` command and by the Python API), and hands the object, or the values it
needs, down. Nothing below the entry point reads the environment, and nothing writes it: a
launcher gives its children their settings through the environment it starts them with
(`Settings.child_environ`), built from this model.

The grammar of the values is the same for every variable, pydantic's (`VALUE_RULES`).

A value that does not parse, and a ``FORMATION_*`` variable that is no setting (a typo, say), is
a `SettingsError` naming the variable; the command line prints it and exits with
``ExitCode.INVALID`` before anything starts. ``FORMATION_UID`` and ``FORMATION_GID`` are not
settings but are accepted: docker compose reads them on the host (`COMPOSE_VARIABLES`).

Zenoh sessions (`Settings.bus_settings`) merge these layers, lowest to highest precedence; every
layer sets only the fields it names, and the result is validated once, after the last layer:

1. the defaults of `bus.config.BusSettings`;
2. the scenario's ``[bus]`` table;
3. the environment, ``FORMATION_ZENOH_*`` (``formation run`` sets ``FORMATION_ZENOH_LEASE_MS``
   for its children on a crowded or virtual-clock run: `formation.launch.crowded`);
4. command-line flags (``--mode``, ``--connect``, ``--pki``): flags win.

If no layer names a mode and an endpoint to connect to is not on this host (not loopback), the
session is a *client* of that router: a peer listening on loopback only could not be reached from
the other hosts, and the router does not relay between peers, so nothing would ever flow. A peer
named explicitly in that situation is refused at once with what to do instead.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, ValidationError, model_validator
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from bus.config import (
    LEASE_MS_MAX,
    LEASE_MS_MIN,
    BusSettings,
    TlsFiles,
    endpoint_is_local,
    split_endpoints,
    validate_endpoint,
)

ENV_PREFIX = "FORMATION_"
DEFAULT_VIRTUAL_WAIT_S = 30.0  # FORMATION_VIRTUAL_WAIT_S when unset, s
COMPOSE_VARIABLES: dict[str, str] = {
    "FORMATION_UID": "user id the recorder container runs as, so that the run directory it "
                     "writes into the mounted ./runs belongs to you (default 1000)",
    "FORMATION_GID": "group id the recorder container runs as (default 1000)",
}
"""Read by ``docker compose`` on the host (``formation compose``'s files), never by formation."""
_KEEP_EMPTY = ("zenoh_connect", "zenoh_listen")  # an empty value means "no endpoint"
VALUE_RULES: tuple[str, ...] = (
    "surrounding blanks are ignored, and an empty value is the same as an unset variable, "
    "except for `FORMATION_ZENOH_CONNECT` and `FORMATION_ZENOH_LISTEN`, where it means no "
    "endpoint",
    "booleans (pydantic's): 1, true, yes, on, y, t or 0, false, no, off, n, f, in any case",
    "lists: comma-separated",
)
"""How every variable's value is read (one line each)."""
INSTEAD: dict[str, str] = {
    "FORMATION_RUN_ID": "the run id is the --run-id flag",
    "FORMATION_LIVE_PORT": "the live view's port is the --live flag",
    "FORMATION_FOLLOWS": "the car a car follows comes from the scenario file",
    "FORMATION_PLAIN_TABLES": "run tables are always plain Parquet now; `formation convert RUN` "
                              "rewrites the tables of an older run directory",
}
"""What to use instead of a ``FORMATION_*`` name that is not a setting but looks like one."""


def env_name(field: str) -> str:
    """The environment variable of the `Settings` field `field` (``rt_pin`` -> FORMATION_RT_PIN)."""
    return ENV_PREFIX + field.upper()


def _priority(value: Any) -> int | str:
    """``auto``, ``off`` (or 0) or a SCHED_FIFO priority 1..99."""
    text = str(value).strip().lower()
    if text in ("auto", "off"):
        return text
    if text == "0":
        return "off"
    if not text.isdigit() or not 1 <= int(text) <= 99:
        raise ValueError("expected auto, off (or 0) or a priority 1..99")
    return int(text)


def _cpus(value: Any) -> tuple[int, ...] | None:
    """Comma-separated CPU numbers (>= 0), sorted, each once."""
    if value is None:
        return None
    problem = "expected CPU numbers such as 0,1"
    items = value.split(",") if isinstance(value, str) else list(value)
    try:
        ids = sorted({int(str(c).strip()) for c in items if str(c).strip()})
    except ValueError as exc:
        raise ValueError(problem) from exc
    if not ids or ids[0] < 0:
        raise ValueError(problem)
    return tuple(ids)


def _endpoints(name: str) -> BeforeValidator:
    """Comma-separated Zenoh endpoints, each checked (`bus.config.validate_endpoint`)."""

    def parse(value: Any) -> list[str] | None:
        if value is None:
            return None
        if isinstance(value, str):
            return split_endpoints(value, name)
        return [validate_endpoint(e, name) for e in value]

    return BeforeValidator(parse)


Priority = Annotated[int | Literal["auto", "off"], BeforeValidator(_priority)]
Cpus = Annotated[tuple[int, ...] | None, NoDecode, BeforeValidator(_cpus)]

_ENVIRON: ContextVar[Mapping[str, str] | None] = ContextVar("formation_environ", default=None)


class _Environ(EnvSettingsSource):
    """The environment source: the mapping `load_settings` was given (os.environ if none)."""

    def _load_env_vars(self) -> Mapping[str, str | None]:
        environ = _ENVIRON.get()
        source = os.environ if environ is None else environ
        return {(k if self.case_sensitive else k.lower()): v for k, v in source.items()}


class Settings(BaseSettings):
    """Every ``FORMATION_*`` variable a formation process reads (module docstring).

    Build it with `load_settings` (the environment, errors naming the variable) or `updated`;
    the fields a source named are ``model_fields_set`` (what `to_environ` passes on).
    """

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", frozen=True,
                                      case_sensitive=False)

    rt_priority: Priority = Field(
        "auto", description="SCHED_FIFO priority of every thread of a car process (real clock): "
        "`auto` runs FIFO at 10 where the system permits it and the run's cars fit the CPUs, "
        "`off` (or 0) time-shared, 1..99 FIFO at that priority whatever the load",
        json_schema_extra={"kind": "auto, off or 1..99"})
    rt_cpus: Cpus = Field(
        None, description="CPU affinity of every car process, e.g. `0,1`; unset: the CPUs the "
        "launcher may use", json_schema_extra={"kind": "CPU numbers, comma-separated"})
    rt_pin: bool = Field(
        False, description="the control thread of car i (scenario order) alone on CPU i mod n of "
        "the n CPUs the car may use, its other threads on the others one FIFO priority below; "
        "for as many cars as CPUs")
    rt_wake_rotate: bool = Field(
        True, description="rotate the order in which the cars wake at a tick (offsets of 20 us, "
        "at most 100 us in all), so that no car is always the last a CPU runs; false: every car "
        "wakes at the tick's time")
    rt_gc_freeze: bool = Field(
        True, description="`gc.collect(); gc.freeze()` in a car process once started up, so the "
        "collector never scans the start-up objects again; false: leave the collector as it is "
        "(diagnostics)")
    zenoh_mode: Literal["peer", "client", "router"] | None = Field(
        None, description="Zenoh session mode; unset: the scenario's `[bus] mode`, else `peer` (a "
        "client when only a remote router is named); `--mode` wins")
    zenoh_connect: Annotated[list[str] | None, NoDecode,
                             _endpoints(env_name("zenoh_connect"))] = Field(
        None, description="endpoints to connect to, e.g. `tcp/10.0.0.1:7447`; empty: none; "
        "unset: the scenario's `[bus] connect`; `--connect` wins",
        json_schema_extra={"kind": "endpoints, comma-separated"})
    zenoh_listen: Annotated[list[str] | None, NoDecode,
                            _endpoints(env_name("zenoh_listen"))] = Field(
        None, description="endpoints to listen on; empty: no listener; unset: the scenario's "
        "`[bus] listen`, else `tcp/127.0.0.1:0` for a peer or a router (an ephemeral loopback "
        "port), none for a client", json_schema_extra={"kind": "endpoints, comma-separated"})
    zenoh_connect_timeout_ms: int | None = Field(
        None, ge=-1, description="how long a session waits to connect, ms (-1: until connected); "
        "unset: the scenario's `[bus]`, else 30000 for a client (a container may start before "
        "its router) and Zenoh's default otherwise")
    zenoh_lease_ms: int | None = Field(
        None, ge=LEASE_MS_MIN, le=LEASE_MS_MAX, description="transport lease, ms: a silent peer "
        "is declared gone after it; unset: the scenario's `[bus] lease_ms`, else 1000, or 10000 "
        "in every process of a crowded or virtual-clock run on the embedded router")
    pki: Path | None = Field(
        None, description="secure profile of `formation car`, `record` and `router`: the PKI "
        "directory (`ca.crt`, `<identity>.crt`, `<identity>.key`, from `formation pki init`); "
        "`--pki` wins", json_schema_extra={"kind": "directory"})
    duration_s: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="`formation car` and `record`: override of "
        "`[scenario] duration_s`, s; `--duration` wins")
    virtual_wait_s: float = Field(
        DEFAULT_VIRTUAL_WAIT_S, gt=0, allow_inf_nan=False, description="virtual clock: wall "
        "time a follower waits for progress from its predecessor before the run fails, s")

    @model_validator(mode="before")
    @classmethod
    def _blank_is_unset(cls, data: Any) -> Any:
        """Strip every text value; drop empty ones (unset), but for the endpoint lists."""
        if not isinstance(data, dict):
            return data
        out = {}
        for key, value in data.items():
            if isinstance(value, str):
                value = value.strip()
                if not value and key not in _KEEP_EMPTY:
                    continue
            out[key] = value
        return out

    @classmethod
    def settings_customise_sources(
        cls, settings_cls: type[BaseSettings], init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource, dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        """Values given to the constructor, then the environment; no dotenv or secrets files."""
        return init_settings, _Environ(settings_cls)

    # ------------------------------------------------------------------ derived settings
    def updated(self, **changes: Any) -> Settings:
        """A copy with `changes` (field names) validated; the fields set so far stay set."""
        values = {name: getattr(self, name) for name in self.model_fields_set}
        values.update(changes)
        with _reading({}):
            return type(self)(**values)

    def to_environ(self) -> dict[str, str]:
        """The ``FORMATION_*`` variables that give a process these settings (the fields set)."""
        return {env_name(name): env_text(getattr(self, name))
                for name in type(self).model_fields if name in self.model_fields_set}

    def child_environ(self, inherited: Mapping[str, str] | None = None) -> dict[str, str]:
        """The environment of a child process with these settings: `inherited` (default: this
        process's environment) without its ``FORMATION_*`` variables, then `to_environ`."""
        base = os.environ if inherited is None else inherited
        env = {k: v for k, v in base.items() if not k.upper().startswith(ENV_PREFIX)}
        env.update(self.to_environ())
        return env

    def bus_layer(self) -> dict[str, Any]:
        """The `BusSettings` fields the ``FORMATION_ZENOH_*`` variables name."""
        prefix = "zenoh_"
        return {name.removeprefix(prefix): getattr(self, name)
                for name in type(self).model_fields
                if name.startswith(prefix) and getattr(self, name) is not None}

    def bus_settings(
        self, base: BusSettings | None = None, *, mode: str | None = None,
        connect: list[str] | None = None, tls: TlsFiles | None = None,
    ) -> BusSettings:
        """One session's settings: the layers of the module docstring merged, then validated.

        Parameters
        ----------
        base : the scenario's ``[bus]`` (only the fields it set count as set).
        mode, connect, tls : command-line flags (None: not given); the caller turns ``--pki``
            or `pki` into `tls`, as it knows the process's identity.

        Raises
        ------
        ValueError
            Naming the variable, flag or field at fault (a pydantic ValidationError is one).
        """
        base = BusSettings() if base is None else base
        data = base.model_dump()
        named = set(base.model_fields_set)
        layer = self.bus_layer()
        data.update(layer)
        named |= set(layer)
        flags: dict[str, Any] = {}
        if mode is not None:
            if mode not in ("peer", "client", "router"):
                raise ValueError(f"--mode: expected peer, client or router, got {mode!r}")
            flags["mode"] = mode
        if connect:
            flags["connect"] = [validate_endpoint(e, "--connect") for e in connect]
        if tls is not None:
            flags["tls"] = tls.model_dump()
        data.update(flags)
        named |= set(flags)
        _client_rule(data, named)
        return BusSettings.model_validate(data)


def _client_rule(data: dict[str, Any], named: set[str]) -> None:
    """A peer with a remote router or TLS becomes a client unless a layer named the mode; an
    unreachable peer named explicitly is refused (module docstring). Changes `data` in place."""
    remote = [e for e in data["connect"] if not endpoint_is_local(e)]
    if data["mode"] == "peer" and (remote or data.get("tls")):
        listen = data.get("listen")
        local_only = listen is None or all(endpoint_is_local(e) for e in listen)
        if "mode" not in named and (local_only or data.get("tls")):
            data["mode"] = "client"
            if listen is not None and "listen" not in named:
                data["listen"] = None
        elif remote and local_only and not data.get("tls"):
            raise ValueError(
                f"mode: a peer listening on loopback only cannot be reached from other hosts, "
                f"so nothing would flow through the router at {remote[0]}: run as a client "
                f"({env_name('zenoh_mode')}=client or --mode client), or listen on an address "
                f"the other hosts reach ({env_name('zenoh_listen')}=tcp/<this host's "
                f"address>:0)"
            )
    if data["mode"] == "client" and "listen" not in named:
        data["listen"] = None


def env_text(value: Any) -> str:
    """A field's value as the text of its variable (parsed back to the same value)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return ",".join(str(v) for v in value)
    if isinstance(value, float):
        return repr(value)
    return str(value)


class SettingsError(ValueError):
    """Bad ``FORMATION_*`` variables; `problems` has one line per variable, naming it."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("; ".join(self.problems))


@contextmanager
def _reading(environ: Mapping[str, str]) -> Iterator[None]:
    token = _ENVIRON.set(environ)
    try:
        yield
    finally:
        _ENVIRON.reset(token)


def _unknown(environ: Mapping[str, str]) -> list[str]:
    """One line per ``FORMATION_*`` variable that is neither a setting nor a compose one."""
    known = [env_name(f) for f in Settings.model_fields]
    problems = []
    for name in sorted(environ):
        upper = name.upper()
        if not upper.startswith(ENV_PREFIX) or upper in known or upper in COMPOSE_VARIABLES:
            continue
        close = difflib.get_close_matches(upper, known, n=1, cutoff=0.9)
        hint = INSTEAD.get(upper) or (f"did you mean {close[0]}?" if close else "")
        problems.append(f"{name}: not a formation setting{'; ' + hint if hint else ''} (every "
                        f"setting is listed by `formation settings` and in docs/settings.md)")
    return problems


def _problem(error: Any, environ: Mapping[str, str]) -> str:
    """One validation error as ``VARIABLE='value': what is wrong``."""
    loc = error.get("loc") or ("",)
    field = str(loc[0])
    name = env_name(field) if field in Settings.model_fields else field
    given = next((v for k, v in environ.items() if k.upper() == name), error.get("input"))
    msg = str(error.get("msg", "invalid"))
    msg = msg.removeprefix("Value error, ").removeprefix(f"{name}: ")
    if error.get("type") == "bool_parsing":
        msg = "expected a boolean (1, true, yes, on or 0, false, no, off)"
    return f"{name}={given!r}: {msg}"


def load_settings(environ: Mapping[str, str] | None = None) -> Settings:
    """The settings `environ` (default: this process's environment) gives; the one reader.

    Raises
    ------
    SettingsError
        Naming every variable at fault: a value that does not parse, or an unknown
        ``FORMATION_*`` variable.
    """
    source = os.environ if environ is None else environ
    problems = _unknown(source)
    try:
        with _reading(source):
            settings = Settings()
    except ValidationError as exc:
        problems += [_problem(e, source) for e in exc.errors()]
    if problems:
        raise SettingsError(problems)
    return settings


def default_settings() -> Settings:
    """The settings of an empty environment (every default)."""
    return load_settings({})


__all__ = [
    "COMPOSE_VARIABLES", "DEFAULT_VIRTUAL_WAIT_S", "ENV_PREFIX", "INSTEAD", "Settings",
    "SettingsError", "VALUE_RULES",
    "default_settings", "env_name", "env_text", "load_settings",
]
