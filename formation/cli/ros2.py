"""ROS 2 on the command line: the ``--ros2`` flags of ``run`` and ``car`` (`ros2_options`), and
``formation robot --ros2 NAME``, a simulated robot (``formation/ros2/robot.py``, docs/ros2.md)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from bus.config import BusSettings
from bus.rmw_zenoh import validate_ros_name
from bus.session import install_signal_handlers, open_session
from formation.cli.settings import with_settings
from formation.exit_codes import ExitCode
from formation.scenario.document import Scenario
from formation.scenario.models import Ros2Section
from formation.settings import Settings

ROUTER_DEFAULT = "tcp/127.0.0.1:7447"  # where rmw_zenohd listens by default


def ros2_options(scenario: Scenario, args: Any) -> Ros2Section:
    """The scenario's ``[ros2]`` with the flags ``--ros2``, ``--ros-domain N``,
    ``--ros-namespace NS`` over it (ValueError naming a bad value)."""
    data = scenario.ros2.model_dump()
    if getattr(args, "ros2", False):
        data["enabled"] = True
    if getattr(args, "ros_domain", None) is not None:
        data["domain_id"] = int(args.ros_domain)
    if getattr(args, "ros_namespace", None) is not None:
        data["namespace"] = str(args.ros_namespace)
    try:
        return Ros2Section.model_validate(data)
    except ValueError as exc:
        raise ValueError(f"--ros-domain / --ros-namespace: {exc}") from None


def ros2_problems(scenario: Scenario, options: Ros2Section, clock: str, inprocess: bool,
                  secure: bool) -> list[str]:
    """Why a run cannot speak ROS 2 as asked ([] when it can, or speaks none)."""
    if not (options.enabled or scenario.ros2_bodies):
        return []
    what = "the ROS 2 view" if options.enabled else f"a ROS 2 body ({scenario.ros2_bodies[0]})"
    if inprocess:
        return [f"{what} needs a distributed run (each car its own process), not --inprocess"]
    if clock != "real":
        return [f"{what} needs the real-time clock, not --clock {clock}"]
    if secure:
        return [f"{what} cannot run with --secure: the access control admits the formation's "
                f"keys only"]
    return scenario.ros2_problems() if options.enabled else []


def add_parser(sub: Any, common: argparse.ArgumentParser, handler: Any) -> None:
    """``formation robot --ros2 NAME``."""
    p = sub.add_parser("robot", parents=[common], help="a simulated ROS 2 robot (unicycle)",
                       description="A simulated ROS 2 robot: a unicycle that integrates its "
                                   "cmd_vel (geometry_msgs/Twist) and publishes odom "
                                   "(nav_msgs/Odometry) through rmw_zenoh's format "
                                   "(docs/ros2.md).")
    p.add_argument("--ros2", metavar="NAME", required=True,
                   help="the robot's name: its topics /NAME/cmd_vel and /NAME/odom")
    p.add_argument("--ros-domain", metavar="N", type=int, default=0, help="ROS_DOMAIN_ID")
    p.add_argument("--connect", metavar="EP", nargs="+", action="extend", default=None,
                   help=f"Zenoh router(s) to connect to (default {ROUTER_DEFAULT}, rmw_zenohd)")
    p.add_argument("--rate-hz", metavar="HZ", type=float, default=50.0,
                   help="odometry rate (default 50)")
    p.add_argument("--cmd-timeout-s", metavar="S", type=float, default=0.5,
                   help="stop when no Twist came for this long (default 0.5 s)")
    p.add_argument("--noise-std-m", metavar="M", type=float, default=0.0,
                   help="Gaussian noise on the reported x, y (default 0)")
    p.add_argument("--latency-s", metavar="S", type=float, default=0.0,
                   help="odometry put this long after its measurement (default 0)")
    p.add_argument("--seed", metavar="N", type=int, default=0, help="noise seed")
    p.add_argument("--frame", metavar="FRAME", default="odom",
                   help="the odometry's frame_id (default odom)")
    for axis, unit in (("x", "m"), ("y", "m"), ("yaw", "rad")):
        p.add_argument(f"--{axis}", metavar=unit.upper(), type=float, default=0.0,
                       help=f"start {axis} ({unit}, default 0)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="stop after S seconds (default: at SIGINT or SIGTERM)")
    p.set_defaults(handler=handler)


@with_settings
def cli_robot(args: argparse.Namespace, settings: Settings) -> int:
    """``formation robot --ros2 NAME``: serve the robot until SIGINT or SIGTERM."""
    # lazy: rosbags (formation/ros2/) only when a command speaks ROS 2
    from formation.ros2.robot import SimRobot

    try:
        name = validate_ros_name(args.ros2, "--ros2 NAME").strip("/")
        bus = settings.bus_settings(BusSettings(), connect=args.connect)
        if not bus.connect:
            bus = bus.with_connect([ROUTER_DEFAULT])
        robot_args = dict(domain_id=args.ros_domain, start=(args.x, args.y, args.yaw),
                          rate_hz=args.rate_hz, cmd_timeout_s=args.cmd_timeout_s,
                          noise_std_m=args.noise_std_m, latency_s=args.latency_s,
                          seed=args.seed, frame=args.frame)
    except ValueError as exc:
        print(f"formation robot: {exc}", file=sys.stderr)
        return ExitCode.INVALID
    stop = install_signal_handlers()
    with open_session(bus) as session:
        try:
            robot = SimRobot(session, name, **robot_args)
        except ValueError as exc:
            print(f"formation robot: {exc}", file=sys.stderr)
            return ExitCode.INVALID
        print(f"robot /{name}: cmd_vel in, odom out at {args.rate_hz:g} Hz on "
              f"{bus.connect[0]} (domain {args.ros_domain})", flush=True)
        try:
            c = robot.run(stop, args.duration)
        finally:
            robot.close()
    print(f"robot /{name}: {c.commands} commands, {c.odometry} odometry, stopped by zero Twist "
          f"{c.stops_zero_twist}x, by its timeout {c.stops_timeout}x, rejected {c.rejected}",
          flush=True)
    return ExitCode.OK
