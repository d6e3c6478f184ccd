"""A simulated ROS 2 robot: ``formation robot --ros2 NAME`` (for demos and tests, no Gazebo).

A unicycle x' = v cos(yaw), y' = v sin(yaw), yaw' = w (REP-103: m, rad, m/s, rad/s) that takes
``/<NAME>/cmd_vel`` (``geometry_msgs/msg/Twist``: linear.x = v, angular.z = w) and publishes
``/<NAME>/odom`` (``nav_msgs/msg/Odometry``, ``frame`` -> ``<NAME>/base_link``, REP-105) at
``rate_hz``, through rmw_zenoh's format (a node ``/<NAME>/base``).

- Commands take effect when they arrive; between two events the state is integrated exactly
  (a circular arc), so the robot adds no discretisation of its own.
- A command older than ``cmd_timeout_s`` stops the robot (v = w = 0), as a real base's command
  watchdog does; how it came to rest (a zero Twist or the timeout) is logged and counted.
- ``noise_std_m``: Gaussian noise on the reported x and y (seeded); ``latency_s``: each odometry
  is put that long after its measurement (stamped at the measurement).
- A Twist that fails to decode (malformed CDR, a NaN) is refused and counted; the robot keeps
  its last command.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from bus.session import StopFlag
from formation.ros2 import messages as msg
from formation.ros2.node import RosNode

log = logging.getLogger("formation.ros2.robot")


@dataclass
class Unicycle:
    """The robot's true state and the command it holds (REP-103 units)."""

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0
    v_mps: float = 0.0
    w_radps: float = 0.0

    def advance(self, dt_s: float) -> None:
        """Integrate exactly over ``dt_s`` (s) with (v, w) held."""
        if dt_s <= 0.0:
            return
        v, w, th = self.v_mps, self.w_radps, self.yaw_rad
        if abs(w * dt_s) > 1e-9:
            th1 = th + w * dt_s
            self.x_m += v / w * (math.sin(th1) - math.sin(th))
            self.y_m -= v / w * (math.cos(th1) - math.cos(th))
            self.yaw_rad = th1
        else:
            mid = th + 0.5 * w * dt_s
            self.x_m += v * math.cos(mid) * dt_s
            self.y_m += v * math.sin(mid) * dt_s
            self.yaw_rad = th + w * dt_s


@dataclass
class RobotCounters:
    """What the robot saw."""

    commands: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    stops_zero_twist: int = 0
    stops_timeout: int = 0
    odometry: int = 0


class SimRobot:
    """The robot node (module docstring); `run` until ``stop`` is set.

    Parameters
    ----------
    session : an open Zenoh session.
    name : the robot's namespace (its topics ``/<name>/cmd_vel``, ``/<name>/odom``).
    domain_id : ROS_DOMAIN_ID.
    start : (x m, y m, yaw rad) at rest.
    rate_hz, cmd_timeout_s, noise_std_m, latency_s, seed, frame : see the module docstring.
    """

    def __init__(self, session: zenoh.Session, name: str, domain_id: int = 0,
                 start: tuple[float, float, float] = (0.0, 0.0, 0.0), rate_hz: float = 50.0,
                 cmd_timeout_s: float = 0.5, noise_std_m: float = 0.0, latency_s: float = 0.0,
                 seed: int = 0, frame: str = "odom") -> None:
        if not (rate_hz > 0 and cmd_timeout_s > 0 and noise_std_m >= 0 and latency_s >= 0):
            raise ValueError("rate_hz and cmd_timeout_s must be > 0, noise and latency >= 0")
        self.node = RosNode(session, domain_id, name, "base")
        self.cmd_sub = self.node.subscriber("cmd_vel", msg.TWIST)
        self.odom_pub = self.node.publisher("odom", msg.ODOMETRY)
        self.child = f"{name}/base_link"
        self.frame = frame
        self.state = Unicycle(*start)
        self.rate_hz, self.cmd_timeout_s = float(rate_hz), float(cmd_timeout_s)
        self.noise_std_m, self.latency_s = float(noise_std_m), float(latency_s)
        self.rng = np.random.default_rng(seed)
        self.counters = RobotCounters()
        self._lock = threading.Lock()
        self._t = time.monotonic()
        self._last_cmd_t = -math.inf
        self._outbox: collections.deque[tuple[float, bytes]] = collections.deque()

    def _at(self, now: float) -> None:
        self.state.advance(now - self._t)
        self._t = now

    def _commands(self, now: float) -> None:
        """Apply the Twists that arrived (each at its place: they are drained often)."""
        for r in self.cmd_sub.drain():
            cmd = msg.decode_twist(r.payload)
            if isinstance(cmd, str):
                self.cmd_sub.reject(cmd)
                self.counters.rejected[cmd] = self.counters.rejected.get(cmd, 0) + 1
                continue
            v, w = cmd
            moving = self.state.v_mps != 0.0 or self.state.w_radps != 0.0
            if moving and v == 0.0 and w == 0.0:
                self.counters.stops_zero_twist += 1
                log.warning("robot: stopped by a zero Twist")
            self.state.v_mps, self.state.w_radps = v, w
            self._last_cmd_t = now
            self.counters.commands += 1

    def step(self, now: float) -> None:
        """Take the commands, watch the timeout, integrate to ``now`` (monotonic s)."""
        self._at(now)
        self._commands(now)
        s = self.state
        if (s.v_mps != 0.0 or s.w_radps != 0.0) and now - self._last_cmd_t > self.cmd_timeout_s:
            s.v_mps = s.w_radps = 0.0
            self.counters.stops_timeout += 1
            log.warning("robot: no Twist for %.3f s: stopped by its command timeout",
                        self.cmd_timeout_s)

    def odometry(self) -> bytes:
        """The odometry of the current state (noise added), stamped now."""
        s = self.state
        nx, ny = (self.rng.normal(0.0, self.noise_std_m, 2) if self.noise_std_m > 0
                  else (0.0, 0.0))
        return msg.encode_odometry(time.time_ns(), self.frame, self.child, s.x_m + nx,
                                   s.y_m + ny, s.yaw_rad, s.v_mps, s.w_radps)

    def run(self, stop: StopFlag, duration_s: float | None = None) -> RobotCounters:
        """Serve until ``stop`` is set (or ``duration_s`` s have passed)."""
        period = 1.0 / self.rate_hz
        poll = min(period, 0.001)
        t_end = math.inf if duration_s is None else time.monotonic() + duration_s
        next_odom = time.monotonic()
        while not stop.is_set() and time.monotonic() < t_end:
            now = time.monotonic()
            self.step(now)
            if now >= next_odom:
                self._outbox.append((now + self.latency_s, self.odometry()))
                next_odom += period
            while self._outbox and self._outbox[0][0] <= now:
                self.odom_pub.put(self._outbox.popleft()[1])
                self.counters.odometry += 1
            time.sleep(poll)
        return self.counters

    def close(self) -> None:
        """Undeclare the robot's node."""
        self.node.close()


__all__ = ["RobotCounters", "SimRobot", "Unicycle"]
