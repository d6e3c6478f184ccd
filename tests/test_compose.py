"""`formation compose`, the committed docker-compose.yml, and running its services locally.

No Docker engine runs here, so the integration test reads docker-compose.yml and starts every
service as a local process: the ``router`` service (the eclipse/zenoh image) is replaced by
``formation router --listen tcp/127.0.0.1:0`` (it prints the port it bound), every other
service runs its entrypoint + command with its environment, ``tcp/router:7447`` mapped to
that endpoint, ``/app/scenarios`` to a directory holding a shortened copy of the scenario, and
the ``./runs`` volume to a temporary directory.

PyYAML is not installed in the venv, so `read_yaml` below reads the subset the generator writes
(block mappings, JSON scalars, JSON flow lists, ``- item`` block sequences) and refuses anything
else, so an unexpected construct fails the test instead of being misread.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import signal
import subprocess
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest

from formation.deploy.compose import (
    ROUTER_ENDPOINT,
    compose_for,
    compose_model,
    render_yaml,
)
from formation.settings import load_settings
from tests.helpers.compose import FORMATION, Proc, interpolate, read_yaml, wait_line

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
COMPOSE_FILE = ROOT / "docker-compose.yml"

# ---------------------------------------------------------------- a reader for the YAML subset







def _chain5_cars() -> list[dict[str, Any]]:
    """The cars of scenarios/chain5.toml, read from the TOML itself (not via scenario.py)."""
    data = tomllib.loads((SCENARIOS / "chain5.toml").read_text(encoding="utf-8"))
    return list(data["cars"])


# ---------------------------------------------------------------------------------- unit tests


def test_reader_refuses_what_it_does_not_know() -> None:
    assert read_yaml('a:\n  b: [1, "x"]\n  c:\n    - "y"\n') == {"a": {"b": [1, "x"], "c": ["y"]}}
    with pytest.raises(ValueError):
        read_yaml("a: &anchor 1\n")
    with pytest.raises(ValueError):
        read_yaml("a: 1\na: 2\n")


def test_chain5_one_service_per_car_plus_router_and_recorder() -> None:
    cars = _chain5_cars()
    assert len(cars) == 6  # the leader and five followers
    doc = read_yaml(compose_for(SCENARIOS / "chain5.toml"))
    services = doc["services"]
    expected = {"router", "recorder"} | {f"car-{c['id'].lower()}" for c in cars}
    assert set(services) == expected
    assert list(services)[0] == "router" and list(services)[-1] == "recorder"

    for car in cars:
        svc = services[f"car-{car['id'].lower()}"]
        command = svc["command"]
        assert svc["entrypoint"] == ["formation"]
        assert command[0] == "car"
        assert command[command.index("--car") + 1] == car["id"]
        assert command[command.index("--scenario") + 1] == "/app/scenarios/chain5.toml"
        assert command[command.index("--run-id") + 1] == "${RUN_ID:-compose}"
        env = svc["environment"]
        assert env["FORMATION_ZENOH_MODE"] == "client"
        assert env["FORMATION_ZENOH_CONNECT"] == ROUTER_ENDPOINT == "tcp/router:7447"
        assert env["FORMATION_ZENOH_LISTEN"] == ""
        assert svc["depends_on"] == ["router"]
        assert svc["labels"]["formation.car"] == car["id"]
        assert svc["labels"]["formation.role"] == car["role"]
        # every variable a service gets is a setting formation reads (a label says the rest)
        assert set(env) <= set(load_settings(env).to_environ()), env
        if car["role"] == "leader":
            assert "follows" not in car
            assert "formation.follows" not in svc["labels"]
        else:
            assert svc["labels"]["formation.follows"] == car["follows"]

    # The wiring is a chain: every follower follows a car of the file, one leader at the root,
    # no car followed twice.
    follows = {
        s["labels"]["formation.car"]: s["labels"].get("formation.follows")
        for name, s in services.items() if name.startswith("car-")
    }
    assert sorted(follows.values(), key=str).count(None) == 1
    preds = [p for p in follows.values() if p is not None]
    assert set(preds) <= set(follows) and len(preds) == len(set(preds)) == 5

    recorder = services["recorder"]
    cmd = recorder["command"]
    assert cmd[0] == "record"
    assert cmd[cmd.index("--out") + 1] == "/app/runs/chain5-compose"
    assert recorder["volumes"] == ["./runs:/app/runs"]


def test_router_service_is_the_pinned_official_image() -> None:
    doc = read_yaml(compose_for(SCENARIOS / "paper.toml"))
    router = doc["services"]["router"]
    version = importlib.metadata.version("eclipse-zenoh")
    assert router["image"] == f"eclipse/zenoh:{version}"
    command = router["command"]
    assert "--no-multicast-scouting" in command
    assert command[command.index("-l") + 1] == "tcp/0.0.0.0:7447"
    bus = tomllib.loads((SCENARIOS / "paper.toml").read_text(encoding="utf-8"))["bus"]
    assert f"transport/link/tx/lease:{bus['lease_ms']}" in command
    assert f"transport/link/tx/keep_alive:{bus['keep_alive']}" in command
    assert "ports" not in router  # nothing is published on the host


def test_yaml_text_reads_back_as_the_model() -> None:
    from formation.scenario.document import load_scenario

    path = SCENARIOS / "chain5.toml"
    model = compose_model(load_scenario(path), path.name)
    text = compose_for(path)
    assert read_yaml(text) == json.loads(json.dumps(model))
    assert compose_for(path) == text  # deterministic
    assert max(len(line) for line in text.splitlines()) <= 100


def test_render_yaml_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        render_yaml({"a": 1.5})
    with pytest.raises(ValueError):
        render_yaml({"a": 1}, header=["not a comment"])


def test_committed_compose_file_is_up_to_date() -> None:
    assert COMPOSE_FILE.read_text(encoding="utf-8") == compose_for(SCENARIOS / "paper.toml"), (
        "docker-compose.yml is stale: run `formation compose scenarios/paper.toml "
        "-o docker-compose.yml`"
    )


def test_cli_compose_writes_the_same_text(tmp_path: Path) -> None:
    out = tmp_path / "compose.yml"
    proc = subprocess.run(
        [FORMATION, "compose", "scenarios/paper.toml", "-o", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert out.read_text(encoding="utf-8") == COMPOSE_FILE.read_text(encoding="utf-8")


# ------------------------------------------------------------------------ process management










@pytest.mark.integration
@pytest.mark.timeout(60)
@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_router_routes_between_clients_and_exits_0_on_signal(
    tmp_path: Path, stop_signal: int
) -> None:
    import zenoh

    from bus.config import BusSettings
    from bus.session import open_session

    router = Proc("router", [FORMATION, "router", "--listen", "tcp/127.0.0.1:0"],
                   os.environ, tmp_path, ROOT, stdout_pipe=True)
    try:
        endpoint = wait_line(router, "formation router listening on ", timeout_s=20.0)
        assert re.fullmatch(r"tcp/127\.0\.0\.1:[0-9]+", endpoint) and not endpoint.endswith(":0")
        client = BusSettings(mode="client", connect=[endpoint])
        key = f"formation/test/compose/{os.getpid()}"
        with open_session(client) as sub_s, open_session(client) as pub_s:
            sub = sub_s.declare_subscriber(key, zenoh.handlers.FifoChannel(16))
            pub = pub_s.declare_publisher(key)
            got: list[bytes] = []
            deadline = time.monotonic() + 10.0
            n = 0
            # Two clients share nothing but the router: a delivered sample went through it.
            # Publish until the subscription has propagated (no fixed sleep).
            while not got and time.monotonic() < deadline:
                pub.put(f"hello {n}".encode())
                n += 1
                sample = sub.try_recv()
                while sample is not None:
                    got.append(sample.payload.to_bytes())
                    sample = sub.try_recv()
                time.sleep(0.01)
            assert got and got[0].startswith(b"hello ")
        router.popen.send_signal(stop_signal)
        assert router.popen.wait(timeout=15) == 0, router.tail()
    finally:
        router.close()


# --------------------------------------------------------------------- local-process compose

#: Shortened run (s): the clutch ends at eps = 2.5 s and the last-10-s window of metrics.json is
#: then [RUN_S - 10, RUN_S] = [4, 14] s, past the clutch transient.
RUN_S = 14.0
#: Convergence bound on every car's RMS error over the last 10 s (leader: |p_L - p*|, follower:
#: the local error |p_F1(t) - p_L(t - T)|), m. Measured on this machine: the in-process harness
#: (`formation run --inprocess --duration 14`, ideal links, simulated time) gives 3.1e-3 m for
#: F1 and 2.9e-3 m for L; this distributed run gave 3.4e-3 m and 3.2e-3 m. The follower starts
#: 0.424 m = |(0.3, -0.3)| off its delayed predecessor, and a follower tracking the wrong delay is
#: off by about |v| T ~ 0.5 m. 0.02 m leaves 6x the ideal figure for real-time jitter on a busy
#: machine and is still 20x below the initial offset; a run whose window still holds the clutch
#: transient already fails it (harness, 13 s run, window [3, 13]: 1.3e-2 m is close, 12 s: 3.3e-2).
CONVERGED_RMS_M = 0.02


@pytest.mark.integration
@pytest.mark.timeout(120)
@pytest.mark.slow
def test_compose_services_run_as_local_processes(tmp_path: Path) -> None:
    doc = read_yaml(COMPOSE_FILE.read_text(encoding="utf-8"))
    services: dict[str, Any] = doc["services"]
    assert "router" in services and "recorder" in services

    # /app/scenarios -> a copy of scenarios/ with the run shortened to RUN_S.
    scen_dir = tmp_path / "scenarios"
    scen_dir.mkdir()
    for src in SCENARIOS.glob("*.toml"):
        text = src.read_text(encoding="utf-8")
        short, n = re.subn(r"(?m)^duration_s\s*=\s*[0-9.]+", f"duration_s = {RUN_S}", text)
        assert n == 1 or "duration_s" not in text, src
        (scen_dir / src.name).write_text(short, encoding="utf-8")
    runs_dir = tmp_path / "runs"
    runs_dir.mkdir()
    logdir = tmp_path / "log"
    logdir.mkdir()

    endpoint = "tcp/127.0.0.1:0"  # the router binds an ephemeral port and prints it: no race
    run_id = f"compose-test-{os.getpid()}"
    variables = {"RUN_ID": run_id}
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("FORMATION_")}

    def _map(arg: str) -> str:
        arg = interpolate(arg, variables)
        arg = arg.replace("/app/scenarios", str(scen_dir)).replace("/app/runs", str(runs_dir))
        return arg.replace(ROUTER_ENDPOINT, endpoint)

    procs: list[Proc] = []
    try:
        router = Proc("router", [FORMATION, "router", "--listen", endpoint], base_env,
                       logdir, ROOT, stdout_pipe=True)
        procs.append(router)
        endpoint = wait_line(router, "formation router listening on ", timeout_s=20.0)
        assert endpoint.startswith("tcp/127.0.0.1:") and not endpoint.endswith(":0"), endpoint

        workers: list[Proc] = []
        for name, svc in services.items():
            if name == "router":
                continue
            argv = [_map(a) for a in list(svc["entrypoint"]) + list(svc["command"])]
            assert argv[0] == "formation"
            argv[0] = FORMATION
            env = dict(base_env)
            env.update({k: _map(str(v)) for k, v in svc.get("environment", {}).items()})
            assert env["FORMATION_ZENOH_CONNECT"] == endpoint
            for volume in svc.get("volumes", []):
                assert volume == "./runs:/app/runs"  # mapped to runs_dir above
            proc = Proc(name, argv, env, logdir, ROOT)
            procs.append(proc)
            workers.append(proc)

        deadline = time.monotonic() + RUN_S + 60.0
        while time.monotonic() < deadline and any(p.popen.poll() is None for p in workers):
            failed = [p for p in workers if p.popen.poll() not in (None, 0)]
            if failed:
                break
            time.sleep(0.1)
        codes = {p.name: p.popen.poll() for p in workers}
        assert all(c == 0 for c in codes.values()), (
            f"exit codes {codes}\n" + "\n".join(p.tail() for p in workers)
        )

        router.popen.send_signal(signal.SIGTERM)
        assert router.popen.wait(timeout=15) == 0, router.tail()

        rec_cmd = services["recorder"]["command"]
        out_dir = Path(_map(rec_cmd[rec_cmd.index("--out") + 1]))
        assert out_dir.parent == runs_dir
        metrics = json.loads((out_dir / "metrics.json").read_text(encoding="utf-8"))
        cars = metrics["cars"]
        car_ids = {
            s["labels"]["formation.car"] for n, s in services.items() if n.startswith("car-")
        }
        assert set(cars) == car_ids
        assert sorted(m["role"] for m in cars.values()).count("leader") == 1
        for car_id, m in cars.items():
            assert m["t_end_s"] >= RUN_S - 0.1, m["t_end_s"]
            rms = m["rms_error_last10s_m"]
            assert rms is not None and rms < CONVERGED_RMS_M, (car_id, rms)
    finally:
        for p in procs:
            p.close()
