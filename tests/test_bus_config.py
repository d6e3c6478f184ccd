"""BusSettings: loopback defaults, validation naming the field, and the layers a process's session
is merged from (defaults < scenario [bus] < environment < flags, `formation.settings`)."""

from __future__ import annotations

import pydantic
import pytest

from bus.config import (
    CLIENT_CONNECT_TIMEOUT_MS,
    REAL_TIME_QUEUE_BATCHES,
    BusSettings,
    validate_endpoint,
)
from formation.settings import SettingsError, load_settings

ENV_CONNECT = "FORMATION_ZENOH_CONNECT"
ENV_CONNECT_TIMEOUT = "FORMATION_ZENOH_CONNECT_TIMEOUT_MS"
ENV_LISTEN = "FORMATION_ZENOH_LISTEN"
ENV_MODE = "FORMATION_ZENOH_MODE"


def resolve_settings(base: BusSettings | None, environ: dict[str, str], **flags) -> BusSettings:
    """A session's settings from `environ` (read as a process reads its own) and flags."""
    return load_settings(environ).bus_settings(base, **flags)


def test_peer_defaults_listen_on_loopback_only_with_a_short_lease() -> None:
    cfg = BusSettings().to_json()
    assert cfg["mode"] == "peer"
    assert cfg["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    assert cfg["scouting"]["multicast"]["enabled"] is False
    tx = cfg["transport"]["link"]["tx"]
    assert (tx["lease"], tx["keep_alive"]) == (1000, 4)
    assert tx["queue"]["size"]["real_time"] == REAL_TIME_QUEUE_BATCHES  # poses ride out stalls
    assert cfg["transport"]["shared_memory"]["enabled"] is False  # corrupted chunks under load
    assert "timeout_ms" not in cfg["connect"]  # a peer never blocks on a missing endpoint
    BusSettings().to_zenoh_config()  # Zenoh accepts it


def test_client_waits_for_its_router_by_default_and_the_timeout_can_be_set() -> None:
    client = BusSettings(mode="client", connect=["tcp/127.0.0.1:7447"])
    assert client.to_json()["connect"]["timeout_ms"] == CLIENT_CONNECT_TIMEOUT_MS
    assert client.to_json()["listen"]["endpoints"] == []
    env = {ENV_CONNECT_TIMEOUT: "2500"}
    assert resolve_settings(client, env).to_json()["connect"]["timeout_ms"] == 2500
    with pytest.raises(SettingsError, match=ENV_CONNECT_TIMEOUT):
        resolve_settings(client, {ENV_CONNECT_TIMEOUT: "soon"})
    with pytest.raises(SettingsError, match=ENV_CONNECT_TIMEOUT):
        resolve_settings(client, {ENV_CONNECT_TIMEOUT: "-2"})


def test_environment_overrides_name_the_variable_on_bad_input() -> None:
    env = {ENV_CONNECT: "tcp/127.0.0.1:7447, tcp/router:7447", ENV_MODE: "client",
           ENV_LISTEN: ""}
    s = resolve_settings(None, env)
    assert s.mode == "client" and s.connect == ["tcp/127.0.0.1:7447", "tcp/router:7447"]
    with pytest.raises(SettingsError, match=ENV_MODE):
        resolve_settings(None, {ENV_MODE: "server"})
    with pytest.raises(SettingsError, match=ENV_CONNECT):
        resolve_settings(None, {ENV_CONNECT: "tcp/127.0.0.1"})


def test_an_empty_listen_means_no_listener_and_an_unset_one_the_default() -> None:
    scenario = BusSettings(listen=["tcp/127.0.0.1:7500"])
    assert resolve_settings(scenario, {ENV_LISTEN: " "}).listen_endpoints == []
    assert resolve_settings(scenario, {}).listen_endpoints == ["tcp/127.0.0.1:7500"]


@pytest.mark.parametrize("bad", ["127.0.0.1:7447", "ftp/host:1", "tcp/host:99999", "tcp/:7447",
                                 "tcp/bad host:1", "tcp/[zz::1]:7447"])
def test_bad_endpoints_are_rejected_with_the_field_named(bad: str) -> None:
    with pytest.raises(ValueError, match="connect"):
        validate_endpoint(bad, "connect")
    with pytest.raises(pydantic.ValidationError, match="connect"):
        BusSettings(connect=[bad])


def test_a_client_needs_a_router_and_does_not_listen() -> None:
    with pytest.raises(pydantic.ValidationError, match="connect"):
        BusSettings(mode="client")
    with pytest.raises(pydantic.ValidationError, match="listen"):
        BusSettings(mode="client", connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:0"])
    with pytest.raises(pydantic.ValidationError):
        BusSettings(lease_ms=10)  # below 100 ms
    with pytest.raises(pydantic.ValidationError):
        BusSettings(unknown_field=1)  # type: ignore[call-arg]


def test_layers_merge_defaults_scenario_environment_flags_and_flags_win() -> None:
    # the environment's client mode with the flag's router: validated once, after every layer
    s = resolve_settings(None, {ENV_MODE: "client"}, connect=["tcp/10.0.0.1:7447"])
    assert s.mode == "client" and s.connect == ["tcp/10.0.0.1:7447"]
    scenario = BusSettings(connect=["tcp/127.0.0.1:7000"], lease_ms=2000)
    s = resolve_settings(scenario, {ENV_CONNECT: "tcp/127.0.0.1:7001"})
    assert s.connect == ["tcp/127.0.0.1:7001"] and s.lease_ms == 2000  # env over scenario
    s = resolve_settings(scenario, {ENV_CONNECT: "tcp/127.0.0.1:7001"},
                         connect=["tcp/127.0.0.1:7002"], mode="peer")
    assert s.connect == ["tcp/127.0.0.1:7002"] and s.mode == "peer"  # flags over both
    with pytest.raises(ValueError, match="--mode"):
        resolve_settings(None, {}, mode="server")


def test_a_remote_router_without_a_mode_makes_a_client_and_an_unreachable_peer_is_refused(
) -> None:
    s = resolve_settings(None, {}, connect=["tcp/10.211.0.1:7447"])
    assert s.mode == "client" and s.listen_endpoints == []
    s = resolve_settings(None, {ENV_LISTEN: "tcp/0.0.0.0:0"}, connect=["tcp/10.211.0.1:7447"])
    assert s.mode == "peer"  # a listener the other hosts can reach: gossip works
    with pytest.raises(ValueError, match="client") as err:
        resolve_settings(None, {ENV_MODE: "peer"}, connect=["tcp/router.lan:7447"])
    assert ENV_LISTEN in str(err.value)
    s = resolve_settings(None, {}, connect=["tcp/127.0.0.1:7447"])
    assert s.mode == "peer"  # one host: the embedded default is unchanged
