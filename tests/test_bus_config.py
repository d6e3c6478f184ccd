"""BusSettings: loopback defaults, validation naming the field, environment overrides."""

from __future__ import annotations

import pydantic
import pytest

from bus.config import (
    CLIENT_CONNECT_TIMEOUT_MS,
    ENV_CONNECT,
    ENV_CONNECT_TIMEOUT,
    ENV_LISTEN,
    ENV_MODE,
    BusSettings,
    validate_endpoint,
)


def test_peer_defaults_listen_on_loopback_only_with_a_short_lease() -> None:
    cfg = BusSettings().to_json()
    assert cfg["mode"] == "peer"
    assert cfg["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    assert cfg["scouting"]["multicast"]["enabled"] is False
    assert cfg["transport"]["link"]["tx"] == {"lease": 1000, "keep_alive": 4}
    assert "timeout_ms" not in cfg["connect"]  # a peer never blocks on a missing endpoint
    BusSettings().to_zenoh_config()  # Zenoh accepts it


def test_client_waits_for_its_router_by_default_and_the_timeout_can_be_set() -> None:
    client = BusSettings(mode="client", connect=["tcp/127.0.0.1:7447"])
    assert client.to_json()["connect"]["timeout_ms"] == CLIENT_CONNECT_TIMEOUT_MS
    assert client.to_json()["listen"]["endpoints"] == []
    env = {ENV_CONNECT_TIMEOUT: "2500"}
    assert BusSettings.from_env(client, env).to_json()["connect"]["timeout_ms"] == 2500
    with pytest.raises(ValueError, match=ENV_CONNECT_TIMEOUT):
        BusSettings.from_env(client, {ENV_CONNECT_TIMEOUT: "soon"})


def test_environment_overrides_name_the_variable_on_bad_input() -> None:
    env = {ENV_CONNECT: "tcp/127.0.0.1:7447, tcp/router:7447", ENV_MODE: "client",
           ENV_LISTEN: ""}
    s = BusSettings.from_env(None, env)
    assert s.mode == "client" and s.connect == ["tcp/127.0.0.1:7447", "tcp/router:7447"]
    with pytest.raises(ValueError, match=ENV_MODE):
        BusSettings.from_env(None, {ENV_MODE: "server"})
    with pytest.raises(ValueError, match=ENV_CONNECT):
        BusSettings.from_env(None, {ENV_CONNECT: "tcp/127.0.0.1"})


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
    from bus.config import resolve_settings

    # the defect: the environment's client mode and the flag's router, validated once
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
    from bus.config import resolve_settings

    s = resolve_settings(None, {}, connect=["tcp/10.211.0.1:7447"])
    assert s.mode == "client" and s.listen_endpoints == []
    s = resolve_settings(None, {ENV_LISTEN: "tcp/0.0.0.0:0"}, connect=["tcp/10.211.0.1:7447"])
    assert s.mode == "peer"  # a listener the other hosts can reach: gossip works
    with pytest.raises(ValueError, match="client") as err:
        resolve_settings(None, {ENV_MODE: "peer"}, connect=["tcp/router.lan:7447"])
    assert ENV_LISTEN in str(err.value)
    s = resolve_settings(None, {}, connect=["tcp/127.0.0.1:7447"])
    assert s.mode == "peer"  # one host: the embedded default is unchanged
