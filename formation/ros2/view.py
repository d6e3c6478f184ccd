"""The ROS 2 view of a run, published by each car process (``formation run --ros2``).

Each car is a ROS 2 node ``/<namespace>/<car>`` and publishes, at its publish instants (the
formation's pose rate), the state at the start of that tick, exactly as its telemetry row has it:

    /<namespace>/<car>/pose   geometry_msgs/msg/PoseStamped   in ``map``
    /<namespace>/<car>/odom   nav_msgs/msg/Odometry           ``map`` -> ``<car>/base_link``,
                                                              twist (v, w) in ``<car>/base_link``
    /tf                       tf2_msgs/msg/TFMessage          ``map`` -> ``<car>/base_link``

and the leader its planned path p*(t) over the run, ``/<namespace>/<car>/path``
(``nav_msgs/msg/Path``, one pose per ``PATH_STEP_S`` with the reference's heading), once when the
run starts and then every ``PATH_PERIOD_S``. Stamps are the UNIX time of the row's run-clock
time (``formation.ros2.messages.stamp_ns``). The position is the car's state (its true state for a
simulated body; its odometry for a ROS 2 body), w the turn rate applied over the tick.

Why in the car process, not in a process of its own that listens to the pose keys: the pose keys
carry the measured position only, so such a process would estimate heading and speed by
differencing noisy samples (and has none at rest), while the car has its exact state; and the
cost on the loop is small (a few CDR encodings and puts per publish instant, off the control
ticks between: ``bench/bench_ros2.py``). Off (the default), nothing of this module runs.
A failing put is counted, never raised into the loop.
"""

from __future__ import annotations

import math

import numpy as np
import zenoh

from agents.references import Reference
from bus.closing import Closing
from formation.ros2 import messages as msg
from formation.ros2.node import RosNode

PATH_STEP_S = 0.1  # spacing of the planned path's poses, s
PATH_PERIOD_S = 1.0  # the path is published again this often, s
TF_TOPIC = "/tf"


def planned_path(reference: Reference, duration_s: float, epoch_unix_s: float,
                 step_s: float = PATH_STEP_S) -> bytes:
    """The leader's reference p*(t), t in [0, duration_s], as a ``nav_msgs/msg/Path`` in
    ``map`` (one pose per ``step_s``, heading atan2(p*'), stamped epoch + t)."""
    n = max(1, int(math.floor(duration_s / step_s + 1e-9)))
    poses = []
    for i in range(n + 1):
        t = min(i * step_s, duration_s)
        r = reference.evaluate(t)
        yaw = math.atan2(float(r.dp[1]), float(r.dp[0]))
        poses.append((msg.stamp_ns(epoch_unix_s, t), float(r.p[0]), float(r.p[1]), yaw))
    return msg.encode_path(msg.stamp_ns(epoch_unix_s, 0.0), msg.MAP_FRAME, poses)


class Ros2View(Closing):
    """One car's share of the ROS 2 view (module docstring).

    Parameters
    ----------
    session : the car process's Zenoh session.
    car_id : the car (a ROS 2 name token).
    domain_id, namespace : the view's ROS domain and namespace.
    reference, duration_s : the leader's p*(t) and the run's duration (s); None for a follower.
    node : share an existing node of the car (its ROS 2 body's), else one of its own.
    """

    def __init__(self, session: zenoh.Session, car_id: str, domain_id: int, namespace: str,
                 reference: Reference | None = None, duration_s: float = 0.0,
                 node: RosNode | None = None) -> None:
        self.car_id = car_id
        self._own_node = node is None
        self.node = node if node is not None else RosNode(session, domain_id, namespace, car_id)
        self.frame = msg.base_link(car_id)
        self.pose_pub = self.node.publisher(f"{car_id}/pose", msg.POSE_STAMPED)
        self.odom_pub = self.node.publisher(f"{car_id}/odom", msg.ODOMETRY)
        self.tf_pub = self.node.publisher(TF_TOPIC, msg.TF_MESSAGE, depth=100)
        self.path_pub = (self.node.publisher(f"{car_id}/path", msg.PATH)
                         if reference is not None else None)
        self._reference = reference
        self._duration_s = float(duration_s)
        self._path: bytes | None = None
        self._next_path_s = -math.inf
        self.epoch_unix_s = math.nan
        self.published = 0

    def start(self, epoch_unix_s: float) -> None:
        """The run's epoch (UNIX s of run-clock 0) is known: stamps can be made."""
        self.epoch_unix_s = float(epoch_unix_s)
        if self._reference is not None:
            self._path = planned_path(self._reference, self._duration_s, self.epoch_unix_s)

    def publish(self, t_s: float, state: np.ndarray, w_radps: float) -> None:
        """Publish the car's ``state`` (x m, y m, theta rad, v m/s) at run-clock ``t_s`` with
        turn rate ``w_radps``; the leader's path too when due. Before `start`: nothing."""
        if not math.isfinite(self.epoch_unix_s):
            return
        x, y, th, v = (float(q) for q in state)
        if not all(map(math.isfinite, (x, y, th, v, w_radps))):
            return  # a diverged car's state: not sent (the car's own log says why)
        ns = msg.stamp_ns(self.epoch_unix_s, t_s)
        self.pose_pub.put(msg.encode_pose_stamped(ns, msg.MAP_FRAME, x, y, th))
        self.odom_pub.put(msg.encode_odometry(ns, msg.MAP_FRAME, self.frame, x, y, th, v,
                                              float(w_radps)))
        self.tf_pub.put(msg.encode_tf(ns, msg.MAP_FRAME, self.frame, x, y, th))
        self.published += 1
        if self.path_pub is not None and self._path is not None and t_s >= self._next_path_s:
            self.path_pub.put(self._path)
            self._next_path_s = t_s + PATH_PERIOD_S

    def counters(self) -> dict[str, float]:
        """What the view did (the car's final report: ``runtime``)."""
        pubs = [p for p in (self.pose_pub, self.odom_pub, self.tf_pub, self.path_pub) if p]
        return {"ros2_view_published": float(self.published),
                "ros2_view_put_failed": float(sum(p.failed for p in pubs))}

    def close(self) -> None:
        """Undeclare the view's endpoints (and its node, if its own); idempotent."""
        for p in (self.pose_pub, self.odom_pub, self.tf_pub, self.path_pub):
            if p is not None:
                p.close()
        if self._own_node:
            self.node.close()


__all__ = ["PATH_PERIOD_S", "PATH_STEP_S", "Ros2View", "TF_TOPIC", "planned_path"]
