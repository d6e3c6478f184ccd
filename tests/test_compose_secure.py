"""The secure compose variant: its file, and its services run as local processes.

As in `tests/test_compose.py` (no Docker engine here), every service of
``docker-compose.secure.yml`` runs as a local process with its entrypoint, command and
environment: ``/run/secrets`` becomes a directory per service holding *only* the secrets that
service lists (copied from a PKI made by the command the header gives), ``tls/0.0.0.0:7447`` /
``tls/router:7447`` become the router's ephemeral ``tls/127.0.0.1`` endpoint (the router
certificate names 127.0.0.1 as well as ``router``), ``/app/scenarios`` a shortened copy of the
scenarios. The run must end with every process exiting 0 and the follower fed by the leader.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import time
from pathlib import Path
from typing import Any

import pytest

from formation.deploy.compose import SECURE_ENDPOINT, SECURE_LISTEN, compose_for
from formation.secure.pki import init_pki
from tests.helpers.compose import FORMATION, Proc, interpolate, read_yaml, wait_line
from tests.helpers.e2e import ROOT, SCENARIOS

SECURE_FILE = ROOT / "docker-compose.secure.yml"
RUN_S = 6.0


def test_committed_secure_compose_file_is_up_to_date() -> None:
    assert SECURE_FILE.read_text(encoding="utf-8") == compose_for(SCENARIOS / "paper.toml",
                                                                  secure=True)


def test_each_service_gets_only_its_own_key() -> None:
    doc = read_yaml(SECURE_FILE.read_text(encoding="utf-8"))
    identities = {"router": "router", "recorder": "recorder", "car-l": "L", "car-f1": "F1"}
    for name, svc in doc["services"].items():
        ident = identities[name]
        assert svc["secrets"] == ["ca.crt", f"{ident}.crt", f"{ident}.key"], name
        assert svc["command"][svc["command"].index("--pki") + 1] == "/run/secrets"
        assert "eclipse/zenoh" not in svc["image"]  # the router enforcing the ACL is ours
    assert set(doc["secrets"]) == {s for svc in doc["services"].values()
                                   for s in svc["secrets"]}
    header = SECURE_FILE.read_text().splitlines()
    assert any("formation pki init pki --scenario scenarios/paper.toml --san router" in h
               for h in header)


@pytest.mark.integration
@pytest.mark.timeout(120)
@pytest.mark.slow
def test_secure_compose_services_run_as_local_processes(tmp_path: Path) -> None:
    doc = read_yaml(SECURE_FILE.read_text(encoding="utf-8"))
    services: dict[str, Any] = doc["services"]
    scen_dir = tmp_path / "scenarios"
    scen_dir.mkdir()
    for src in SCENARIOS.glob("*.toml"):
        text = re.sub(r"(?m)^duration_s\s*=\s*[0-9.]+", f"duration_s = {RUN_S}",
                      src.read_text(encoding="utf-8"))
        (scen_dir / src.name).write_text(text, encoding="utf-8")
    runs_dir, logdir, pki = tmp_path / "runs", tmp_path / "log", tmp_path / "pki"
    runs_dir.mkdir()
    logdir.mkdir()
    init_pki(pki, ["L", "F1"], sans=["router"])  # the header's command
    variables = {"RUN_ID": f"compose-secure-{os.getpid()}"}
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("FORMATION_")}
    endpoint = "tls/127.0.0.1:0"

    def secrets_for(name: str, svc: dict[str, Any]) -> Path:
        d = tmp_path / "secrets" / name
        d.mkdir(parents=True)
        for secret in svc["secrets"]:
            source = doc["secrets"][secret]["file"]
            assert source.startswith("./pki/")
            shutil.copy2(pki / source[len("./pki/"):], d / secret)
        return d

    def argv_env(name: str, svc: dict[str, Any]) -> tuple[list[str], dict[str, str]]:
        sec = secrets_for(name, svc)

        def m(arg: str) -> str:
            arg = interpolate(arg, variables).replace("/run/secrets", str(sec))
            arg = arg.replace("/app/scenarios", str(scen_dir)).replace("/app/runs", str(runs_dir))
            return arg.replace(SECURE_ENDPOINT, endpoint).replace(SECURE_LISTEN, endpoint)

        argv = [m(a) for a in list(svc["entrypoint"]) + list(svc["command"])]
        assert argv[0] == "formation"
        env = dict(base_env)
        env.update({k: m(str(v)) for k, v in svc.get("environment", {}).items()})
        return [FORMATION, *argv[1:]], env

    procs: list[Proc] = []
    try:
        argv, env = argv_env("router", services["router"])
        router = Proc("router", argv, env, logdir, ROOT, stdout_pipe=True)
        procs.append(router)
        endpoint = wait_line(router, "formation router listening on ", timeout_s=20.0)
        assert endpoint.startswith("tls/127.0.0.1:"), endpoint
        workers = []
        for name, svc in services.items():
            if name == "router":
                continue
            argv, env = argv_env(name, svc)
            assert env["FORMATION_ZENOH_CONNECT"] == endpoint
            workers.append(Proc(name, argv, env, logdir, ROOT))
        procs.extend(workers)
        deadline = time.monotonic() + RUN_S + 60.0
        while time.monotonic() < deadline and any(p.popen.poll() is None for p in workers):
            if any(p.popen.poll() not in (None, 0) for p in workers):
                break
            time.sleep(0.1)
        codes = {p.name: p.popen.poll() for p in workers}
        assert all(c == 0 for c in codes.values()), (
            f"exit codes {codes}\n" + "\n".join(p.tail() for p in workers))
        router.popen.send_signal(signal.SIGTERM)
        assert router.popen.wait(timeout=15) == 0, router.tail()
        metrics = json.loads(next(runs_dir.glob("*/metrics.json")).read_text())
        link = metrics["links"]["L->F1"]
        assert link["samples"] >= 0.8 * RUN_S * 100 and link["rejected_total"] == 0, link
    finally:
        for p in procs:
            p.close()
