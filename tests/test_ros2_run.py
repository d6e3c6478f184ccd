"""ROS 2 over the formation's bus, end to end: real ``formation run`` processes, a Zenoh router on
127.0.0.1 standing in for ``rmw_zenohd``, and on the other side zenoh-ros2-sdk, an implementation
of rmw_zenoh's protocol this project did not write (``tests/peers/ros2_sdk_peer.py``: it computes
the type hashes and decodes the CDR with its own code, from ``tests/ros2_msgs``).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agents.references import make_reference
from bus import rmw_zenoh as rz
from bus.session import EmbeddedRouter, open_session
from formation.analysis.metrics_file import load_metrics
from formation.ros2 import messages as m
from formation.rundir.directory import RunDirectory
from formation.scenario.document import load_scenario
from tests.helpers.e2e import PYTHON, ROOT, SCENARIOS, launch, stop_all, wait_exit, wait_running

pytestmark = pytest.mark.integration

PEER = ROOT / "tests" / "peers" / "ros2_sdk_peer.py"
F1_START = ("2.541", "-0.791", "0.971")  # the paper's follower by the offset rule (x, y, yaw)


@pytest.fixture
def router() -> Iterator[EmbeddedRouter]:
    with EmbeddedRouter() as r:
        yield r


class Peer:
    """One ros2_sdk_peer.py subprocess (ended by its PID)."""

    def __init__(self, router: EmbeddedRouter, out: Path, *args: str) -> None:
        self.out = out
        out.write_text("")
        self.proc = subprocess.Popen(
            [str(PYTHON), str(PEER), *args, "--router", router.endpoint.split("/", 1)[1],
             "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
            text=True, start_new_session=True)
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "READY"

    def lines(self) -> list[dict]:
        return [json.loads(s) for s in self.out.read_text().splitlines() if s.strip()]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def scenario(tmp: Path, name: str, duration_s: float, body: bool, extra: str = "") -> Path:
    """The paper's scenario, ``duration_s`` long; F1's body the robot ``/robot1`` if ``body``."""
    text = (SCENARIOS / "paper.toml").read_text()
    text = text.replace('name = "paper"', f'name = "{name}"')
    text = text.replace("duration_s = 40.0", f"duration_s = {duration_s}")
    if body:
        text = text.replace("[cars.follower]                     # interpretation",
                            '[cars.body]\nkind = "ros2"\nnamespace = "robot1"\n\n'
                            # a differential-drive robot's limits: no reversing, a
                            # bounded turn rate
                            "[cars.limits]\nv_max_mps = 3.0\nv_min_mps = 0.0\n"
                            "w_max_radps = 4.0\n\n"
                            f"{extra}\n[cars.follower]                     # interpretation")
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def run(tmp: Path, router: EmbeddedRouter, scn: Path, *flags: str, timeout_s: float = 150.0
        ) -> tuple[int, Path]:
    out = tmp / scn.stem
    r = launch(scn, out, *flags, env={"FORMATION_ZENOH_CONNECT": router.endpoint})
    try:
        rc = wait_exit(r, timeout_s)
    finally:
        stop_all(r)
    return rc, out


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_ros2_view_is_what_the_run_directory_holds(tmp_path: Path, router: EmbeddedRouter
                                                   ) -> None:
    peer = Peer(router, tmp_path / "listen.jsonl", "listen",
                "--topic", "/formation/L/pose=geometry_msgs/msg/PoseStamped",
                "--topic", "/formation/F1/odom=nav_msgs/msg/Odometry",
                "--topic", "/formation/L/path=nav_msgs/msg/Path",
                "--topic", "/tf=tf2_msgs/msg/TFMessage", "--discover-after-s", "2")
    try:
        rc, out = run(tmp_path, router, scenario(tmp_path, "view", 4.0, body=False), "--ros2")
        time.sleep(0.5)
    finally:
        peer.stop()
    assert rc == 0
    epoch = load_metrics(out).run.epoch_unix_s
    zero = m.stamp_ns(epoch, 0.0)
    tel = RunDirectory.open(out).read_telemetry()
    lines = peer.lines()
    by_topic: dict[str, list[dict]] = {}
    for ln in lines:
        if "topic" in ln:
            by_topic.setdefault(ln["topic"], []).append(ln["msg"])

    def row(car: str, stamp: dict) -> int:
        t = (stamp["sec"] * 1_000_000_000 + stamp["nanosec"] - zero) * 1e-9
        i = int(np.argmin(np.abs(tel[car]["t_s"] - t)))
        assert abs(tel[car]["t_s"][i] - t) < 1e-6, f"no row of {car} at t = {t}"
        return i

    poses = by_topic["/formation/L/pose"]
    assert len(poses) >= 300  # 100 Hz for 4 s, minus the start of the subscription
    for p in poses:
        assert p["header"]["frame_id"] == "map"
        i = row("L", p["header"]["stamp"])
        pos, q = p["pose"]["position"], p["pose"]["orientation"]
        assert abs(pos["x"] - tel["L"]["x_m"][i]) <= 1e-9
        assert abs(pos["y"] - tel["L"]["y_m"][i]) <= 1e-9
        yaw = math.atan2(2 * q["w"] * q["z"], 1 - 2 * q["z"] ** 2)
        assert abs(_wrap(yaw - tel["L"]["theta_rad"][i])) <= 1e-9
    odoms = by_topic["/formation/F1/odom"]
    assert len(odoms) >= 300
    for o in odoms:
        assert (o["header"]["frame_id"], o["child_frame_id"]) == ("map", "F1/base_link")
        i = row("F1", o["header"]["stamp"])
        pos = o["pose"]["pose"]["position"]
        assert abs(pos["x"] - tel["F1"]["x_m"][i]) <= 1e-9
        assert abs(pos["y"] - tel["F1"]["y_m"][i]) <= 1e-9
        assert abs(o["twist"]["twist"]["linear"]["x"] - tel["F1"]["v_mps"][i]) <= 1e-12
    frames = {t["child_frame_id"] for msg in by_topic["/tf"] for t in msg["transforms"]}
    assert frames == {"L/base_link", "F1/base_link"}
    paths = by_topic["/formation/L/path"]
    assert 2 <= len(paths) <= 6  # once at the start, then at 1 Hz
    ref = make_reference(load_scenario(out / "scenario.toml").to_sim_config().reference)
    for k, pose in enumerate(paths[0]["poses"]):
        p = ref.evaluate(k * 0.1).p
        assert abs(pose["pose"]["position"]["x"] - p[0]) <= 1e-9
        assert abs(pose["pose"]["position"]["y"] - p[1]) <= 1e-9
    assert len(paths[0]["poses"]) == 41
    # the graph while the run lasted; F1/pose and L/odom have no subscriber, so only the cars'
    # publisher tokens can put them there
    snapshots = [dict((n, t) for n, t in ln["discovery"]) for ln in lines if "discovery" in ln]
    found = max(snapshots, key=len)
    for car in ("L", "F1"):
        assert found[f"/formation/{car}/pose"] == ["geometry_msgs/msg/PoseStamped"]
        assert found[f"/formation/{car}/odom"] == ["nav_msgs/msg/Odometry"]
    assert found["/formation/L/path"] == ["nav_msgs/msg/Path"]
    assert found["/tf"] == ["tf2_msgs/msg/TFMessage"]


def _hostile(router: EmbeddedRouter, stop: threading.Event) -> None:
    """Puts on the robot's odom topic: malformed CDR, NaN odometry, another type hash."""
    good = rz.topic_key(0, "/robot1/odom", m.ODOMETRY, m.TYPE_HASHES[m.ODOMETRY])
    other = good.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    nan = m.encode_odometry(time.time_ns(), "map", "robot1/base_link", math.nan, 0.0, 0.0,
                            0.0, 0.0)
    with open_session(router.peer_settings()) as s:
        seq = 0
        while not stop.wait(0.2):
            seq += 1
            att = rz.Attachment(seq, time.time_ns(), b"\x01" * 16).encode()
            ok = m.encode_odometry(time.time_ns(), "map", "x", 9.0, 9.0, 0.0, 0.0, 0.0)
            for key, payload in ((good, b"\x00\x01\x00\x00\xff\xff"), (good, nan),
                                 (other, ok)):
                s.put(key, payload, attachment=att, encoding=zenoh.Encoding("application/cdr"))


@pytest.mark.slow
def test_an_independent_robot_is_f1s_body(tmp_path: Path, router: EmbeddedRouter) -> None:
    """The SDK's unicycle drives F1 as well as the project's own robot node does (both at
    50 Hz odometry), while hostile samples on its odom topic are refused and counted."""
    scn = scenario(tmp_path, "body", 20.0, body=True)
    robot = Peer(router, tmp_path / "robot.jsonl", "robot", "--ns", "robot1", "--x",
                 F1_START[0], "--y", F1_START[1], "--yaw", F1_START[2])
    stop = threading.Event()
    hostile = threading.Thread(target=_hostile, args=(router, stop), daemon=True)
    hostile.start()
    try:
        rc, out = run(tmp_path, router, scn)
    finally:
        stop.set()
        hostile.join(10)
        time.sleep(0.3)
        robot.stop()
    assert rc == 0
    metrics = load_metrics(out)
    f1 = metrics.cars["F1"]
    assert not f1.diverged
    sdk_err = f1.rms_error_last10s_m
    assert sdk_err is not None and sdk_err < 0.02  # the pair converges
    rt = metrics.run.final_reports["F1"].runtime
    assert rt is not None
    assert rt.body_odom_rejected_malformed_cdr and rt.body_odom_rejected_malformed_cdr > 0
    assert rt.body_odom_rejected_non_finite and rt.body_odom_rejected_non_finite > 0
    assert rt.body_odom_rejected_type_hash and rt.body_odom_rejected_type_hash > 0
    assert rt.body_odom_accepted and rt.body_odom_accepted > 500  # ~50 Hz for 20 s
    body = RunDirectory.open(out).read_body()["F1"]
    cmd = body["event"] == 0
    assert np.all(np.abs(body["v_mps"][cmd]) <= 3.0)
    assert cmd.sum() >= 19_000  # one Twist per tick
    assert np.all(np.abs(body["x_m"][~cmd]) < 50)  # the hostile (9, 9) odometry never taken
    events = robot.lines()
    stops = [e["stopped"] for e in events if "stopped" in e]
    assert stops and stops[-1] == "zero_twist"  # the car's last word at its end
    assert events[-1]["state"][3:] == [0.0, 0.0]

    # the same scenario with the project's own robot node as the body, at 50 Hz odometry
    own = subprocess.Popen([str(PYTHON), "-m", "formation", "robot", "--ros2", "robot1",
                            "--connect", router.endpoint, "--rate-hz", "50", "--x", F1_START[0],
                            "--y", F1_START[1], "--yaw", F1_START[2]], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True)
    try:
        rc2, out2 = run(tmp_path / "own", router, scenario(_mk(tmp_path / "own"), "own", 20.0,
                                                            body=True))
    finally:
        own.send_signal(signal.SIGTERM)
        own.wait(10)
    assert rc2 == 0
    own = load_metrics(out2).cars["F1"]
    assert not own.diverged, own.diverged_at_s
    own_err = own.rms_error_last10s_m
    assert own_err is not None
    assert sdk_err <= 3.0 * own_err, f"SDK robot {sdk_err:.3g} m vs own robot {own_err:.3g} m"


def _mk(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def _commands_after(out: Path, t_s: float) -> np.ndarray:
    body = RunDirectory.open(out).read_body()["F1"]
    after = (body["event"] == 0) & (body["t_s"] >= t_s + 1e-9)
    return np.column_stack((body["v_mps"][after], body["w_radps"][after]))


@pytest.mark.slow
def test_killed_car_leaves_the_robot_to_its_command_timeout(tmp_path: Path,
                                                             router: EmbeddedRouter) -> None:
    scn = scenario(tmp_path, "kill", 8.0, body=True)
    scn.write_text(scn.read_text() + '\n[[faults]]\ncar = "F1"\nkind = "kill"\nat_s = 3.0\n')
    robot = Peer(router, tmp_path / "robot.jsonl", "robot", "--ns", "robot1", "--x",
                 F1_START[0], "--y", F1_START[1], "--yaw", F1_START[2], "--cmd-timeout-s", "0.5")
    try:
        run(tmp_path, router, scn)
        time.sleep(0.5)
    finally:
        robot.stop()
    events = robot.lines()
    stops = [e["stopped"] for e in events if "stopped" in e]
    assert stops == ["timeout"]  # SIGKILL: no zero Twist could be sent
    assert events[-1]["state"][3:] == [0.0, 0.0]


@pytest.mark.slow
def test_ctrl_c_sends_a_zero_twist(tmp_path: Path, router: EmbeddedRouter) -> None:
    scn = scenario(tmp_path, "ctrlc", 30.0, body=True)
    robot = Peer(router, tmp_path / "robot.jsonl", "robot", "--ns", "robot1", "--x",
                 F1_START[0], "--y", F1_START[1], "--yaw", F1_START[2], "--cmd-timeout-s", "2.0")
    r = launch(scn, tmp_path / "ctrlc", env={"FORMATION_ZENOH_CONNECT": router.endpoint})
    try:
        wait_running(r, ["F1"], 2.0, 90.0)
        os.kill(r.pid, signal.SIGINT)
        assert wait_exit(r, 90.0) == 130
    finally:
        stop_all(r)
        time.sleep(0.3)
        robot.stop()
    events = robot.lines()
    stops = [e["stopped"] for e in events if "stopped" in e]
    assert stops == ["zero_twist"]


@pytest.mark.slow
def test_stale_odometry_halts_the_car_with_zero_twists(tmp_path: Path,
                                                       router: EmbeddedRouter) -> None:
    scn = scenario(tmp_path, "stale", 8.0, body=True)
    robot = Peer(router, tmp_path / "robot.jsonl", "robot", "--ns", "robot1", "--x",
                 F1_START[0], "--y", F1_START[1], "--yaw", F1_START[2], "--cmd-timeout-s", "5")
    r = launch(scn, tmp_path / "stale", env={"FORMATION_ZENOH_CONNECT": router.endpoint})
    try:
        wait_running(r, ["F1"], 2.0, 90.0)
        os.kill(robot.proc.pid, signal.SIGSTOP)  # its odometry stops (and so does it)
        time.sleep(1.5)
        os.kill(robot.proc.pid, signal.SIGCONT)
        wait_exit(r, 90.0)
    finally:
        stop_all(r)
        robot.stop()
    out = tmp_path / "stale"
    metrics = load_metrics(out)
    f1 = metrics.cars["F1"]
    assert f1.diverged and f1.diverged_at_s is not None
    halted = metrics.run.final_reports["F1"].runtime.halted  # type: ignore[union-attr]
    assert halted is not None and halted.startswith("odometry stale")
    cmds = _commands_after(out, f1.diverged_at_s)
    assert len(cmds) > 1000 and np.all(cmds == 0.0)
    assert [e["stopped"] for e in robot.lines() if "stopped" in e] == ["zero_twist"]


@pytest.mark.slow
def test_divergence_sends_zero_twists(tmp_path: Path, router: EmbeddedRouter) -> None:
    scn = scenario(tmp_path, "diverge", 6.0, body=True,
                   extra="[cars.divergence]\nmax_error_m = 0.3\n")
    robot = Peer(router, tmp_path / "robot.jsonl", "robot", "--ns", "robot1", "--x",
                 F1_START[0], "--y", F1_START[1], "--yaw", F1_START[2], "--ignore-commands")
    try:
        _, out = run(tmp_path, router, scn)
    finally:
        robot.stop()
    metrics = load_metrics(out)
    f1 = metrics.cars["F1"]
    assert f1.diverged and f1.diverged_at_s is not None
    halted = metrics.run.final_reports["F1"].runtime.halted  # type: ignore[union-attr]
    assert halted is not None and halted.startswith("tracking error")
    cmds = _commands_after(out, f1.diverged_at_s)
    assert len(cmds) > 500 and np.all(cmds == 0.0)
    before = _commands_after(out, 0.0)
    assert np.any(before[:, 0] > 0.0)  # it did command motion before
