"""A ROS 2 peer written with zenoh-ros2-sdk, an implementation of rmw_zenoh's protocol that this
project did not write (pure Python, no ROS install). Integration tests start it as a subprocess:
the SDK keeps one Zenoh session per process.

Its message definitions come from ``tests/ros2_msgs`` (the SDK's loader would clone them from the
internet); the SDK computes every type hash from them with its own code.

Roles
-----
listen : subscribe to ``--topic TOPIC=TYPE`` (repeatable); write one JSON line per message to
    ``--out`` (the topic, the SDK's decoded fields); after ``--discover-after-s`` write the SDK's
    graph discovery (``get_topic_names_and_types``) as a line ``{"discovery": ...}``, and again
    every second.
robot : a unicycle robot: Twist in on ``/<ns>/cmd_vel``, Odometry out on ``/<ns>/odom`` at
    ``--rate-hz`` (frame ``odom``... as given). It integrates exactly between commands (each Twist
    takes effect when it arrives), stops by itself when no Twist came for ``--cmd-timeout-s``,
    and writes JSON lines of events to ``--out``: every 0.1 s its state, each command
    (``{"cmd": [v, w]}`` only when it changes) and how it came to rest (``{"stopped": "zero_twist" |
    "timeout"}``). ``--ignore-commands``: it never moves (to make a car diverge);
    ``--nan-odometry``: every odometry it publishes is NaN (a broken sensor).

Every role prints ``READY`` (flushed) when its endpoints are declared and runs until SIGTERM or
SIGINT.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path

MSG_DIR = Path(__file__).resolve().parents[1] / "ros2_msgs"


def _sdk():  # the SDK is told where the definitions are before anything else loads them
    import zenoh_ros2_sdk as sdk

    sdk.get_registry(str(MSG_DIR))
    return sdk


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _stop_event() -> threading.Event:
    ev = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: ev.set())
    return ev


def _fields(msg: object) -> object:
    """A rosbags message as plain JSON values."""
    if hasattr(msg, "__dataclass_fields__"):
        return {k: _fields(getattr(msg, k)) for k in msg.__dataclass_fields__
                if not k.startswith("__")}
    if hasattr(msg, "tolist"):
        return msg.tolist()
    if isinstance(msg, list):
        return [_fields(m) for m in msg]
    return msg


def listen(args: argparse.Namespace) -> int:
    sdk = _sdk()
    stop = _stop_event()
    out = open(args.out, "a", buffering=1)  # noqa: SIM115 - closed at the end
    lock = threading.Lock()
    subs = []
    for spec in args.topic:
        topic, _, typ = spec.partition("=")

        def cb(msg: object, topic: str = topic) -> None:
            with lock:
                out.write(json.dumps({"topic": topic, "msg": _fields(msg)}) + "\n")

        subs.append(sdk.ROS2Subscriber(topic=topic, msg_type=typ, callback=cb,
                                       domain_id=args.domain, router_ip=args.host,
                                       router_port=args.port))
    _say("READY")
    if args.discover_after_s is not None:
        stop.wait(args.discover_after_s)
        while not stop.is_set():  # a snapshot of the graph every second
            found = sdk.get_topic_names_and_types(domain_id=args.domain, router_ip=args.host,
                                                  router_port=args.port, timeout=1.0)
            with lock:
                out.write(json.dumps({"discovery": found}) + "\n")
            stop.wait(1.0)
    stop.wait()
    for s in subs:
        s.close()
    out.close()
    return 0


class Unicycle:
    """x' = v cos(yaw), y' = v sin(yaw), yaw' = w with (v, w) held between commands (exact)."""

    def __init__(self, x: float, y: float, yaw: float) -> None:
        self.x, self.y, self.yaw = x, y, yaw
        self.v = self.w = 0.0
        self.t = time.monotonic()

    def advance(self, now: float) -> None:
        dt = now - self.t
        self.t = now
        if dt <= 0.0:
            return
        if abs(self.w) > 1e-12:
            yaw1 = self.yaw + self.w * dt
            r = self.v / self.w
            self.x += r * (math.sin(yaw1) - math.sin(self.yaw))
            self.y -= r * (math.cos(yaw1) - math.cos(self.yaw))
            self.yaw = yaw1
        else:
            self.x += self.v * math.cos(self.yaw) * dt
            self.y += self.v * math.sin(self.yaw) * dt


def robot(args: argparse.Namespace) -> int:
    sdk = _sdk()
    stop = _stop_event()
    out = open(args.out, "a", buffering=1)  # noqa: SIM115 - closed at the end
    body = Unicycle(args.x, args.y, args.yaw)
    lock = threading.Lock()
    last_cmd = [time.monotonic(), None]  # arrival time, (v, w)
    moving = [False]

    def on_twist(msg: object) -> None:
        now = time.monotonic()
        v, w = float(msg.linear.x), float(msg.angular.z)  # type: ignore[attr-defined]
        with lock:
            body.advance(now)
            if not args.ignore_commands:
                body.v, body.w = v, w
            if last_cmd[1] != (v, w):
                out.write(json.dumps({"t": time.time(), "cmd": [v, w]}) + "\n")
            if moving[0] and v == 0.0 and w == 0.0:
                out.write(json.dumps({"t": time.time(), "stopped": "zero_twist"}) + "\n")
                moving[0] = False
            elif v != 0.0 or w != 0.0:
                moving[0] = True
            last_cmd[0], last_cmd[1] = now, (v, w)

    sub = sdk.ROS2Subscriber(topic=f"/{args.ns}/cmd_vel", msg_type="geometry_msgs/msg/Twist",
                             callback=on_twist, domain_id=args.domain, router_ip=args.host,
                             router_port=args.port, node_name=f"{args.ns}_base")
    pub = sdk.ROS2Publisher(topic=f"/{args.ns}/odom", msg_type="nav_msgs/msg/Odometry",
                            domain_id=args.domain, router_ip=args.host, router_port=args.port,
                            node_name=f"{args.ns}_odometry")
    Time = sdk.get_message_class("builtin_interfaces/msg/Time")
    Header = sdk.get_message_class("std_msgs/msg/Header")
    Point = sdk.get_message_class("geometry_msgs/msg/Point")
    Quat = sdk.get_message_class("geometry_msgs/msg/Quaternion")
    Pose = sdk.get_message_class("geometry_msgs/msg/Pose")
    PoseCov = sdk.get_message_class("geometry_msgs/msg/PoseWithCovariance")
    Vec = sdk.get_message_class("geometry_msgs/msg/Vector3")
    Twist = sdk.get_message_class("geometry_msgs/msg/Twist")
    TwistCov = sdk.get_message_class("geometry_msgs/msg/TwistWithCovariance")
    import numpy as np

    _say("READY")
    period = 1.0 / args.rate_hz
    next_t = time.monotonic()
    next_log = 0.0
    while not stop.is_set():
        next_t += period
        stop.wait(max(0.0, next_t - time.monotonic()))
        now = time.monotonic()
        with lock:
            body.advance(now)
            if moving[0] and now - last_cmd[0] > args.cmd_timeout_s:
                body.v = body.w = 0.0  # the base's own command timeout
                moving[0] = False
                out.write(json.dumps({"t": time.time(), "stopped": "timeout"}) + "\n")
            x, y, yaw, v, w = body.x, body.y, body.yaw, body.v, body.w
        if now >= next_log:
            out.write(json.dumps({"t": time.time(), "state": [x, y, yaw, v, w]}) + "\n")
            next_log = now + 0.1
        if args.nan_odometry:
            x = y = v = math.nan
        ns = time.time_ns()
        pub.publish(
            header=Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=args.frame),
            child_frame_id=f"{args.ns}/base_link",
            pose=PoseCov(pose=Pose(position=Point(x=x, y=y, z=0.0),
                                   orientation=Quat(x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                    w=math.cos(yaw / 2))),
                         covariance=np.zeros(36)),
            twist=TwistCov(twist=Twist(linear=Vec(x=v, y=0.0, z=0.0),
                                       angular=Vec(x=0.0, y=0.0, z=w)),
                           covariance=np.zeros(36)))
    sub.close()
    pub.close()
    out.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("role", choices=("listen", "robot"))
    p.add_argument("--router", required=True, help="host:port of the Zenoh router")
    p.add_argument("--domain", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--topic", action="append", default=[], help="listen: TOPIC=pkg/msg/Type")
    p.add_argument("--discover-after-s", type=float, default=None)
    p.add_argument("--ns", default="robot1")
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--cmd-timeout-s", type=float, default=0.5)
    p.add_argument("--frame", default="map")
    p.add_argument("--x", type=float, default=0.0)
    p.add_argument("--y", type=float, default=0.0)
    p.add_argument("--yaw", type=float, default=0.0)
    p.add_argument("--ignore-commands", action="store_true")
    p.add_argument("--nan-odometry", action="store_true")
    args = p.parse_args(argv)
    args.host, _, port = args.router.rpartition(":")
    args.port = int(port)
    return listen(args) if args.role == "listen" else robot(args)


if __name__ == "__main__":
    raise SystemExit(main())
