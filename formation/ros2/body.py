"""A car whose body is a ROS 2 robot (``[cars.body] kind = "ros2"``, docs/ros2.md).

The car process runs no integrator for such a car. Around each tick of its loop:

1. `Ros2Body.take` drains the robot's ``odom`` (``nav_msgs/msg/Odometry``): each message is
   decoded, checked (type hash, attachment, CDR, finite values) and stamped on arrival, on the
   car's clock, like a pose sample; refused ones are counted by reason, never raised;
2. `Ros2Body.measure` gives the car its measured state at the tick: the newest odometry's pose,
   carried forward over its age (t_k - arrival) by the commands the car sent the robot since
   it arrived (`CommandTrack`: the robot does what it is told, as the car's own plant would;
   before the first command, by the odometry's own twist). The law thus sees a car that
   answers its commands between odometry messages (tens of Hz against the law's 1 kHz) and
   through a late one, never a car frozen at its last report. Odometry older than the car's
   stale policy (``[cars.reconstruction] stale_timeout_s``), or none yet, halts the car
   (`agents.car.Car.halt`: it comes to rest, latched, reason in ``metrics.json``);
3. the car ticks on `RobotPlant`: the law's input u = (a, w) meets the car's limits as on a
   simulated plant, and a drives the commanded speed v_c (the unicycle's speed state, the law's
   dynamic extension) within [v_min, v_max] (v_min unset: -v_max);
4. `Ros2Body.command` sends ``cmd_vel`` (``geometry_msgs/msg/Twist``): linear.x = the mean of v_c
   over the tick, angular.z = w; a zero Twist once the car is halted or diverged. The speed sent
   never exceeds ``v_max_mps`` (required for a ROS 2 body) in either direction.

`Ros2Body.stop` sends zero Twists (``STOP_REPEATS``): the car process calls it on every way out
(the end, a stop request, SIGINT or SIGTERM, an exception). A SIGKILL leaves nothing to send: the
robot's own command timeout has to stop it (docs/ros2.md).

Every command sent and every odometry accepted is a row of the car's body table
(``body/<car>.parquet``, ``BODY_COLUMNS``): run-clock time, ``event`` (0 command, 1 odometry),
v, w, and for odometry the pose and its header stamp on the run clock.
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agents.config import ActuatorLimits, InitialState
from agents.plant import Plant
from formation.ros2 import messages as msg
from formation.ros2.node import RosNode

log = logging.getLogger("formation.car")

STOP_REPEATS = 3  # zero Twists sent on the way out (a lost one is covered by the next)
HISTORY = 64  # odometry messages kept: a late, catching-up tick uses those that had arrived
COMMANDS_KEPT = 8192  # commands kept for the carrying-forward (8 s at 1 kHz: > any stale policy)
EVENT_COMMAND, EVENT_ODOMETRY = 0.0, 1.0


class RobotPlant(Plant):
    """The car's body hook for a robot (`agents.car.Car`'s ``body``): ``state`` is the robot's
    measured pose with the commanded speed v_c; ``advance`` applies the car's limits and moves
    v_c by the commanded acceleration, and integrates nothing else.

    v_c stays within [v_min, v_max]; without ``v_min_mps``, within [-v_max, v_max] (a robot is
    never told a speed above ``v_max_mps``, forwards or backwards).

    Parameters
    ----------
    limits : the car's actuator limits (``v_max_mps`` set).
    initial : where the robot is believed to be until its first odometry (speed 0).
    """

    def __init__(self, limits: ActuatorLimits, initial: InitialState) -> None:
        if limits.v_max_mps is None:
            raise ValueError("a ROS 2 body needs limits.v_max_mps")
        super().__init__(InitialState(initial.x_m, initial.y_m, initial.theta_rad, 0.0), limits)
        self.v_hi = float(limits.v_max_mps)
        self.v_lo = -self.v_hi if limits.v_min_mps is None else float(limits.v_min_mps)
        self.v_before = 0.0  # v_c at the start of the last advance, m/s

    def set_pose(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        """The measured pose (m, rad) the next tick sees."""
        self._state[0], self._state[1], self._state[2] = x_m, y_m, yaw_rad

    def advance(self, u: np.ndarray, dt_s: float, substeps: int = 1) -> bool:
        """Apply the limits to u = (a, w) and move v_c by a over ``dt_s`` (s), within
        [v_lo, v_hi]; True when a limit acted (counted in ``saturations``)."""
        u_applied, acted = self.limit(u, dt_s)
        self.v_before = float(self._state[3])
        v = self.v_before + float(u_applied[0]) * dt_s
        self._state[3] = min(max(v, self.v_lo), self.v_hi)
        if acted:
            self.saturations += 1
        self.last_applied = u_applied
        return acted

    def command(self) -> tuple[float, float]:
        """(v m/s, w rad/s) for the robot over the last tick: v_c's mean over it, w applied."""
        v = 0.5 * (self.v_before + float(self._state[3]))
        return min(max(v, self.v_lo), self.v_hi), float(self.last_applied[1])


class CommandTrack:
    """A pose carried forward by the commands sent since (module docstring, step 2).

    `sent` records each command (v m/s, w rad/s) at the car-clock time it was sent; it holds
    until the next one, as on the robot. `pose_at` moves a unicycle (exact arcs) from a pose at
    ``t_from_s`` to ``t_s``: by the command in effect at ``t_from_s`` (or, before any, by
    ``twist``), then by each command sent in between. Evaluations of the same origin at
    non-decreasing times continue from the last command reached (one or two steps per tick).
    """

    def __init__(self, kept: int = COMMANDS_KEPT) -> None:
        self._t: collections.deque[float] = collections.deque(maxlen=kept)
        self._vw: collections.deque[tuple[float, float]] = collections.deque(maxlen=kept)
        self._n = 0  # commands recorded ever (absolute index of the next one)
        # last evaluation: its origin, then (t, x, y, yaw, (v, w), absolute index of the next
        # command) at the last command it reached
        self._origin: tuple[float, float, float, float] | None = None
        self._at: tuple[float, float, float, float, tuple[float, float], int] | None = None

    def sent(self, t_s: float, v_mps: float, w_radps: float) -> None:
        """A command sent at ``t_s`` (car clock, s)."""
        self._t.append(float(t_s))
        self._vw.append((float(v_mps), float(w_radps)))
        self._n += 1

    @staticmethod
    def _step(x: float, y: float, yaw: float, v: float, w: float, dt: float
              ) -> tuple[float, float, float]:
        """The unicycle's exact motion over ``dt`` (s) at (v, w) held: a circular arc."""
        if dt <= 0.0:
            return x, y, yaw
        th = yaw + w * dt
        if abs(w * dt) > 1e-9:
            return (x + v / w * (math.sin(th) - math.sin(yaw)),
                    y - v / w * (math.cos(th) - math.cos(yaw)), th)
        mid = yaw + 0.5 * w * dt
        return x + v * math.cos(mid) * dt, y + v * math.sin(mid) * dt, th

    def pose_at(self, t_from_s: float, pose: tuple[float, float, float],
                twist: tuple[float, float], t_s: float) -> tuple[float, float, float]:
        """The pose (m, m, rad) at ``t_s`` of one at ``t_from_s`` (car clock, s), carried by
        the commands sent in [t_from_s, t_s) (before any: ``twist``, (v m/s, w rad/s))."""
        origin = (float(t_from_s), *pose)
        first = self._n - len(self._t)  # absolute index of the oldest command kept
        at = self._at
        if at is None or self._origin != origin or t_s < at[0] or at[5] < first:
            # the command in effect at t_from_s: the last one sent at or before it
            j = len(self._t)
            while j > 0 and self._t[j - 1] > t_from_s:
                j -= 1
            vw = self._vw[j - 1] if j > 0 else (float(twist[0]), float(twist[1]))
            at = (float(t_from_s), *pose, vw, first + j)
            self._origin = origin
        t, x, y, yaw, vw, nxt = at
        while nxt < self._n and self._t[nxt - first] < t_s:
            t_c = self._t[nxt - first]
            x, y, yaw = self._step(x, y, yaw, vw[0], vw[1], t_c - t)
            t, vw = t_c, self._vw[nxt - first]
            nxt += 1
        self._at = (t, x, y, yaw, vw, nxt)
        return self._step(x, y, yaw, vw[0], vw[1], t_s - t)


@dataclass
class _Newest:
    """The newest accepted odometry and its arrival (car clock, s)."""

    odom: msg.Odometry
    t_arrival_s: float


class Ros2Body:
    """The ROS 2 robot of one car (module docstring).

    Parameters
    ----------
    node : the car's ROS 2 node (its session, domain and namespace are the robot's topics').
    namespace, cmd_vel, odom : the robot's namespace and topics (``[cars.body]``).
    plant : the car's `RobotPlant`.
    stale_s : odometry older than this halts the car, s.
    true_time : car-clock seconds -> run-clock seconds (the tables' time).
    """

    def __init__(self, node: RosNode, namespace: str, cmd_vel: str, odom: str,
                 plant: RobotPlant, stale_s: float,
                 true_time: Callable[[float], float] = lambda t: t) -> None:
        self.plant = plant
        self.stale_s = float(stale_s)
        self.track = CommandTrack()
        self.true_time = true_time
        ns = namespace.strip("/")
        self.cmd_pub = node.publisher(cmd_vel if cmd_vel.startswith("/") or not ns
                                      else f"/{ns}/{cmd_vel}", msg.TWIST)
        self.odom_sub = node.subscriber(odom if odom.startswith("/") or not ns
                                        else f"/{ns}/{odom}", msg.ODOMETRY, capacity=64)
        self.rows: list[tuple[float, ...]] = []
        self.newest: _Newest | None = None
        self._history: collections.deque[_Newest] = collections.deque(maxlen=HISTORY)
        self.epoch_unix_s = math.nan
        self.reordered = 0
        self.stopped_twists = 0
        self.halted_why = ""

    # ------------------------------------------------------------------ odometry
    def start(self, epoch_unix_s: float) -> None:
        """The run's epoch (UNIX s of run-clock 0): odometry stamps map onto the run clock."""
        self.epoch_unix_s = float(epoch_unix_s)

    def take(self, t_arrival_s: float, record: bool = True) -> int:
        """Drain the odometry that arrived, stamped ``t_arrival_s`` (car clock, s; -inf before
        the run clock is known); how many were accepted; rows only when ``record``. Never
        raises."""
        n = 0
        for r in self.odom_sub.drain():
            od = msg.decode_odometry(r.payload)
            if isinstance(od, str):
                self.odom_sub.reject(od)
                continue
            if self.newest is not None and od.stamp_ns < self.newest.odom.stamp_ns:
                self.reordered += 1  # older than what the car has: not used, counted
                continue
            self.newest = _Newest(od, float(t_arrival_s))
            self._history.append(self.newest)
            n += 1
            if not record:
                continue
            stamp = (od.stamp_ns * 1e-9 - self.epoch_unix_s
                     if math.isfinite(self.epoch_unix_s) else math.nan)
            self.rows.append((self.true_time(t_arrival_s), EVENT_ODOMETRY, od.v_mps, od.w_radps,
                              od.x_m, od.y_m, od.yaw_rad, stamp))
        return n

    def pose_at(self, t_s: float) -> tuple[float, float, float] | None:
        """The robot's pose (m, m, rad) at car-clock ``t_s``: the newest odometry carried over
        its age by the commands sent since it arrived (`CommandTrack`; before the first, by its
        twist); None when there is none or it is older than ``stale_s``. Only odometry that
        had arrived by ``t_s`` counts (a late tick that catches up sees what its own time saw,
        as a follower's history does)."""
        newest = next((h for h in reversed(self._history) if h.t_arrival_s <= t_s), None)
        if newest is None:
            return None
        od = newest.odom
        if float(t_s) - newest.t_arrival_s > self.stale_s:
            return None
        return self.track.pose_at(newest.t_arrival_s, (od.x_m, od.y_m, od.yaw_rad),
                                  (od.v_mps, od.w_radps), float(t_s))

    def measure(self, t_s: float) -> str | None:
        """Set the plant's pose for the tick at car-clock ``t_s``; None when fresh, else why
        the car must halt."""
        pose = self.pose_at(t_s)
        if pose is None:
            if self.newest is None:
                return "no odometry from the robot"
            return (f"odometry stale: the newest is {t_s - self.newest.t_arrival_s:.3f} s old "
                    f"(> {self.stale_s:g} s)")
        self.plant.set_pose(*pose)
        return None

    # ------------------------------------------------------------------ commands
    def command(self, t_s: float, halted: bool) -> None:
        """Send the tick's command (a zero Twist when ``halted``); ``t_s`` car clock, s."""
        v, w = (0.0, 0.0) if halted else self.plant.command()
        self.cmd_pub.put(msg.encode_twist(v, w))
        self.track.sent(t_s, v, w)
        self.rows.append((self.true_time(t_s), EVENT_COMMAND, v, w, math.nan, math.nan,
                          math.nan, math.nan))

    def stop(self, t_s: float = math.nan) -> None:
        """Send ``STOP_REPEATS`` zero Twists (every way out of the car process); never raises."""
        for _ in range(STOP_REPEATS):
            self.cmd_pub.put(msg.encode_twist(0.0, 0.0))
        self.stopped_twists += STOP_REPEATS
        if not math.isnan(t_s):
            self.track.sent(t_s, 0.0, 0.0)
        self.rows.append((t_s if math.isnan(t_s) else self.true_time(t_s), EVENT_COMMAND, 0.0,
                          0.0, math.nan, math.nan, math.nan, math.nan))

    def take_rows(self) -> list[tuple[float, ...]]:
        """The body table's rows since the last call."""
        rows, self.rows = self.rows, []
        return rows

    def counters(self) -> dict[str, float]:
        """What the body saw (the car's final report: ``runtime``, ``CarRuntime``'s names)."""
        rej = self.odom_sub.rejected
        decoded = sum(rej.get(k, 0) for k in ("malformed_cdr", "non_finite"))
        return {
            "body_cmd_sent": float(self.cmd_pub.seq),
            "body_cmd_put_failed": float(self.cmd_pub.failed),
            "body_odom_accepted": float(self.odom_sub.accepted - decoded - self.reordered),
            "body_odom_reordered": float(self.reordered),
            "body_odom_rejected_malformed_cdr": float(rej.get("malformed_cdr", 0)),
            "body_odom_rejected_non_finite": float(rej.get("non_finite", 0)),
            "body_odom_rejected_type_hash": float(rej.get("type_hash", 0)),
            "body_odom_rejected_attachment": float(sum(
                rej.get(k, 0) for k in ("missing", "attachment_size", "gid_length"))),
        }


__all__ = ["BODY_EVENTS", "EVENT_COMMAND", "EVENT_ODOMETRY", "CommandTrack", "RobotPlant",
           "Ros2Body", "STOP_REPEATS"]
BODY_EVENTS = {"command": EVENT_COMMAND, "odometry": EVENT_ODOMETRY}
