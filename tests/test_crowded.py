"""formation.launch.crowded: the plan of a real-time run of many cars, and its lease on real
sessions.

The integration test stalls a real peer process (SIGSTOP) for longer than the project's 1 s
lease and checks that, with the crowded lease in its environment, its liveliness token stays;
then that a SIGKILL is still seen at once (the kernel closes the socket, not the lease).
"""

from __future__ import annotations

import signal
import time

import pytest

from bus.config import BusSettings
from bus.keys import RunKeys
from bus.liveliness import LivelinessWatcher
from bus.session import EmbeddedRouter, open_session
from formation.launch.crowded import (
    CROWDED_LEASE_MS,
    bus_plan,
    is_crowded,
    raise_router_threads,
    router_priority,
    usable_cpus,
)
from formation.process.rt_loop import (
    AUTO_CARS_PER_CPU,
    AUTO_CPU_SHARE,
    AUTO_PRIORITY,
    AUTO_TICK_CPU_S,
)
from formation.settings import Settings, SettingsError, default_settings, load_settings
from tests.helpers.peers import SIGKILL_DETECT_BOUND_S, start_peer

ENV_LEASE = "FORMATION_ZENOH_LEASE_MS"
NONE = default_settings()


def env(**variables: str) -> Settings:
    """The settings of an environment of ``FORMATION_<NAME>`` variables (the one parser)."""
    return load_settings({f"FORMATION_{k.upper()}": v for k, v in variables.items()})


def child(plan_lease_ms: int | None) -> Settings:
    """A child's settings as the launcher gives them: through its environment, read back."""
    parent = NONE if plan_lease_ms is None else NONE.updated(zenoh_lease_ms=plan_lease_ms)
    return load_settings(parent.child_environ({}))


def test_crowded_means_more_cars_than_the_per_cpu_bound() -> None:
    slow = 10.0  # Hz: the CPU need is negligible, only the count matters
    assert not is_crowded(AUTO_CARS_PER_CPU * 2, slow, cpus=2)  # chain5 (6 cars) on 2 CPUs: no
    assert is_crowded(AUTO_CARS_PER_CPU * 2 + 1, slow, cpus=2)
    assert is_crowded(21, slow, cpus=2) and not is_crowded(21, slow, cpus=8)


def test_crowded_means_too_much_cpu_too() -> None:
    # 8 cars at 1 kHz on 2 CPUs: few enough per CPU, but they need more than the CPU share,
    # so they run time-shared and overloaded: the same protection as too many cars
    need = 8 * 1000.0 * AUTO_TICK_CPU_S
    assert 8 <= AUTO_CARS_PER_CPU * 2 and need > AUTO_CPU_SHARE * 2
    assert is_crowded(8, 1000.0, cpus=2) and not is_crowded(8, 100.0, cpus=2)
    assert not is_crowded(6, 1000.0, cpus=2)  # chain5 at 1 kHz fits (its cars are FIFO)


def test_the_cars_cpu_list_counts_not_the_launchers() -> None:
    assert usable_cpus(env(rt_cpus="1")) == 1  # each car narrows its affinity to it
    plan = bus_plan(6, 1000.0, "real", lease_named=False, settings=env(rt_cpus="1"))
    assert plan.crowded  # six 1 kHz cars on one CPU


def test_the_router_runs_above_cars_the_user_raised() -> None:
    plan = bus_plan(21, 100.0, "real", lease_named=False, settings=env(rt_priority="50"), cpus=2)
    assert plan.router_priority == 51 and router_priority("auto") == AUTO_PRIORITY + 1
    assert router_priority(99) == 99


def test_a_virtual_run_gets_the_long_lease_whatever_its_size() -> None:
    for n in (2, 21):
        plan = bus_plan(n, 1000.0, "virtual", lease_named=False, settings=NONE, cpus=2)
        assert plan.lease_ms == CROWDED_LEASE_MS
        assert not plan.crowded and plan.router_priority is None and "virtual" in plan.why
    named = bus_plan(21, 1000.0, "virtual", lease_named=True, settings=NONE, cpus=2)
    assert named.lease_ms is None


def test_plan_of_chain20_sets_the_lease_in_every_process_and_raises_the_router() -> None:
    plan = bus_plan(21, 100.0, "real", lease_named=False, settings=NONE, cpus=2)
    assert plan.crowded and plan.lease_ms == CROWDED_LEASE_MS
    assert plan.router_settings().lease_ms == CROWDED_LEASE_MS  # the router's side too
    assert plan.router_settings().mode == "router"
    assert plan.router_priority == AUTO_PRIORITY + 1
    # the children read the same value back from the environment the launcher builds
    session = child(plan.lease_ms).bus_settings(BusSettings(mode="peer"))
    assert session.lease_ms == CROWDED_LEASE_MS
    assert session.to_json()["transport"]["link"]["tx"]["lease"] == CROWDED_LEASE_MS


@pytest.mark.parametrize("n_cars", [2, 6])
def test_runs_that_are_not_crowded_keep_the_project_settings(n_cars: int) -> None:
    plan = bus_plan(n_cars, 1000.0, "real", lease_named=False, settings=NONE, cpus=2)
    assert not plan.crowded and plan.lease_ms is None and plan.router_priority is None
    assert plan.router_settings().lease_ms == BusSettings().lease_ms


def test_a_lease_the_user_set_wins_and_time_shared_keeps_the_router_time_shared() -> None:
    named = bus_plan(21, 100.0, "real", lease_named=True, settings=NONE, cpus=2)
    assert named.crowded and named.lease_ms is None
    user = bus_plan(21, 100.0, "real", lease_named=False, settings=env(zenoh_lease_ms="3000"),
                    cpus=2)
    assert user.lease_ms is None
    off = bus_plan(21, 100.0, "real", lease_named=False, settings=env(rt_priority="off"),
                   cpus=2)
    assert off.router_priority is None and raise_router_threads(None) == "router time-shared"


@pytest.mark.parametrize("text", ["abc", "-5", "99", "600001", "1.5"])
def test_a_bad_lease_in_the_environment_names_the_variable(text: str) -> None:
    with pytest.raises(SettingsError, match=ENV_LEASE):
        load_settings({ENV_LEASE: text})


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_crowded_lease_outlasts_a_stall_and_a_kill_is_still_seen_at_once(monkeypatch) -> None:
    plan = bus_plan(21, 100.0, "real", lease_named=False, settings=NONE, cpus=2)
    stall_s = 2.5 * BusSettings().lease_ms / 1000  # a 1 s lease drops the peer after ~0.9 s
    run_id, car = "itest-crowded", "car3"
    for name, value in child(plan.lease_ms).to_environ().items():
        monkeypatch.setenv(name, value)  # the peer process's environment, as the launcher's
    peers: list = []
    with EmbeddedRouter(plan.router_settings()) as router, \
            open_session(router.peer_settings(lease_ms=CROWDED_LEASE_MS)) as s:
        watcher = LivelinessWatcher(s, RunKeys(run_id))
        try:
            peer = start_peer(peers, router, "token", run_id, car, time.time(), "--env-settings")
            assert watcher.wait_for([car], timeout_s=10.0)
            peer.signal(signal.SIGSTOP)
            t_end = time.monotonic() + stall_s
            try:
                while time.monotonic() < t_end:
                    watcher.poll()
                    assert car in watcher.alive, "token lost during a stall shorter than the lease"
                    time.sleep(0.01)
            finally:
                peer.signal(signal.SIGCONT)
            t_kill = time.monotonic()
            peer.signal(signal.SIGKILL)
            assert watcher.wait_gone([car], timeout_s=SIGKILL_DETECT_BOUND_S + 2.0, poll_s=0.0005)
            event = watcher.last_event(car, alive=False)
            assert event is not None
            assert 0.0 <= event.t_monotonic_s - t_kill < SIGKILL_DETECT_BOUND_S
        finally:
            for p in peers:
                p.kill_group()
            watcher.close()
