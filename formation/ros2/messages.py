"""The ROS 2 messages this project speaks, in CDR, through rosbags' type store (no ROS install).

Only this module builds or parses ROS 2 messages. rosbags (``Stores.ROS2_KILTED``) owns the
definitions, the CDR encoding and the REP-2016 type hashes (``TYPE_HASHES``, the last part of
every topic key, ``bus/rmw_zenoh.py``); nothing here encodes a byte by hand.

Units and frames: REP-103 (m, rad, m/s, rad/s; x forward, z up, yaw counter-clockwise about z);
REP-105 frames: poses in the world frame ``map``, a car's body frame ``<car>/base_link``. A pose's
orientation is the yaw quaternion (0, 0, sin(yaw / 2), cos(yaw / 2)); an odometry's twist is in
its child frame (linear.x = v forward, angular.z = w).

Times: ``builtin_interfaces/Time`` is the UNIX time of run-clock t, ``epoch + t``, computed in
integer nanoseconds (:func:`stamp_ns`: the epoch rounded to 1 ns, plus t rounded to 1 ns), so a
stamp maps back to the run clock to 1 ns.

Decoding never raises: :func:`decode_twist` and :func:`decode_odometry` return the values or the
reason they were refused (``malformed_cdr``, ``non_finite``), for the caller to count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

__all__ = [
    "MAP_FRAME", "ODOMETRY", "PATH", "POSE_STAMPED", "TF_MESSAGE", "TWIST", "TYPE_HASHES",
    "Odometry", "base_link", "decode_odometry", "decode_twist", "encode_odometry", "encode_path",
    "encode_pose_stamped", "encode_tf", "encode_twist", "quaternion_yaw", "stamp_ns",
    "yaw_quaternion",
]

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
PATH = "nav_msgs/msg/Path"
TWIST = "geometry_msgs/msg/Twist"
MAP_FRAME = "map"
CDR_SLACK_BYTES = 3  # trailing alignment padding a writer may leave after the last field

_STORE = get_typestore(Stores.ROS2_KILTED)
_T = _STORE.types
TYPE_HASHES: dict[str, str] = {t: _STORE.hash_rihs01(t)
                               for t in (POSE_STAMPED, ODOMETRY, TF_MESSAGE, PATH, TWIST)}
"""REP-2016 hash (``RIHS01_...``) of each message type used, from rosbags' definitions."""


def base_link(car_id: str) -> str:
    """The body frame of a car, ``<car>/base_link`` (REP-105)."""
    return f"{car_id}/base_link"


def stamp_ns(epoch_unix_s: float, t_s: float) -> int:
    """UNIX time of run-clock ``t_s`` (s), in ns: the epoch to the nearest ns plus t to the
    nearest ns (whole seconds apart from the fraction: 1e9 epoch is past float64's 2^53)."""
    sec = math.floor(epoch_unix_s)
    return sec * 1_000_000_000 + round((epoch_unix_s - sec) * 1e9) + round(t_s * 1e9)


def yaw_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw_rad`` about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw_rad), math.cos(0.5 * yaw_rad)


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    """The yaw (rad, in (-pi, pi]) of a quaternion (its rotation about z)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _time(ns: int) -> Any:
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return _T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _header(ns: int, frame: str) -> Any:
    return _T["std_msgs/msg/Header"](stamp=_time(ns), frame_id=frame)


def _pose(x: float, y: float, yaw: float) -> Any:
    qx, qy, qz, qw = yaw_quaternion(yaw)
    return _T["geometry_msgs/msg/Pose"](
        position=_T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
        orientation=_T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))


def _vector(x: float, z: float = 0.0) -> Any:
    return _T["geometry_msgs/msg/Vector3"](x=float(x), y=0.0, z=float(z))


def _twist(v: float, w: float) -> Any:
    return _T[TWIST](linear=_vector(v), angular=_T["geometry_msgs/msg/Vector3"](
        x=0.0, y=0.0, z=float(w)))


def _cdr(msg: Any, typename: str) -> bytes:
    return bytes(_STORE.serialize_cdr(msg, typename))


def encode_pose_stamped(ns: int, frame: str, x: float, y: float, yaw: float) -> bytes:
    """``geometry_msgs/msg/PoseStamped`` at UNIX time ``ns`` (ns), in ``frame`` (m, rad)."""
    return _cdr(_T[POSE_STAMPED](header=_header(ns, frame), pose=_pose(x, y, yaw)), POSE_STAMPED)


def encode_odometry(ns: int, frame: str, child: str, x: float, y: float, yaw: float, v: float,
                    w: float) -> bytes:
    """``nav_msgs/msg/Odometry``: the pose of ``child`` in ``frame`` (m, rad) and its twist in
    ``child`` (v m/s forward, w rad/s about z); covariances zero (unknown)."""
    cov = np.zeros(36)
    msg = _T[ODOMETRY](
        header=_header(ns, frame), child_frame_id=child,
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(x, y, yaw), covariance=cov),
        twist=_T["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(v, w), covariance=cov))
    return _cdr(msg, ODOMETRY)


def encode_tf(ns: int, parent: str, child: str, x: float, y: float, yaw: float) -> bytes:
    """``tf2_msgs/msg/TFMessage`` with one transform ``parent`` -> ``child`` (m, rad)."""
    qx, qy, qz, qw = yaw_quaternion(yaw)
    tf = _T["geometry_msgs/msg/TransformStamped"](
        header=_header(ns, parent), child_frame_id=child,
        transform=_T["geometry_msgs/msg/Transform"](
            translation=_T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=0.0),
            rotation=_T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)))
    return _cdr(_T[TF_MESSAGE](transforms=[tf]), TF_MESSAGE)


def encode_path(ns: int, frame: str, poses: list[tuple[int, float, float, float]]) -> bytes:
    """``nav_msgs/msg/Path`` stamped ``ns``, of poses (stamp ns, x m, y m, yaw rad) in
    ``frame``."""
    stamped = [_T[POSE_STAMPED](header=_header(t, frame), pose=_pose(x, y, yaw))
               for t, x, y, yaw in poses]
    return _cdr(_T[PATH](header=_header(ns, frame), poses=stamped), PATH)


def encode_twist(v_mps: float, w_radps: float) -> bytes:
    """``geometry_msgs/msg/Twist``: linear.x = v (m/s), angular.z = w (rad/s), the rest 0."""
    return _cdr(_twist(v_mps, w_radps), TWIST)


def _decode(payload: bytes, typename: str) -> Any | None:
    """The message, or None when ``payload`` is not exactly one CDR message of ``typename``."""
    if len(payload) < 4 or payload[0] != 0 or payload[1] not in (0, 1):
        return None  # encapsulation header: CDR big (0x0000) or little (0x0001) endian
    try:
        msg = _STORE.deserialize_cdr(payload, typename)
        n = len(_STORE.serialize_cdr(msg, typename, little_endian=payload[1] == 1))
    except Exception:  # noqa: BLE001 - rosbags raises several kinds on hostile bytes
        return None
    return msg if n <= len(payload) <= n + CDR_SLACK_BYTES else None


def decode_twist(payload: bytes) -> tuple[float, float] | str:
    """(linear.x m/s, angular.z rad/s) of a Twist, or why it was refused; never raises."""
    msg = _decode(payload, TWIST)
    if msg is None:
        return "malformed_cdr"
    v, w = float(msg.linear.x), float(msg.angular.z)
    if not (math.isfinite(v) and math.isfinite(w)):
        return "non_finite"
    return v, w


@dataclass(frozen=True, slots=True)
class Odometry:
    """What a car takes from a robot's odometry (REP-103 units).

    Attributes
    ----------
    stamp_ns : header stamp, ns since the UNIX epoch.
    frame, child : header.frame_id, child_frame_id.
    x_m, y_m, yaw_rad : the pose in ``frame`` (yaw from the quaternion).
    v_mps, w_radps : twist.linear.x and twist.angular.z, in ``child``.
    """

    stamp_ns: int
    frame: str
    child: str
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    w_radps: float


def decode_odometry(payload: bytes) -> Odometry | str:
    """The odometry, or why it was refused (``malformed_cdr``; ``non_finite``: a NaN or an
    infinity in the pose or the twist, or a zero quaternion); never raises."""
    msg = _decode(payload, ODOMETRY)
    if msg is None:
        return "malformed_cdr"
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    tw = msg.twist.twist
    values = (p.x, p.y, q.x, q.y, q.z, q.w, tw.linear.x, tw.angular.z)
    if not all(math.isfinite(float(v)) for v in values) or (q.x, q.y, q.z, q.w) == (0, 0, 0, 0):
        return "non_finite"
    st = msg.header.stamp
    return Odometry(
        stamp_ns=int(st.sec) * 1_000_000_000 + int(st.nanosec), frame=str(msg.header.frame_id),
        child=str(msg.child_frame_id), x_m=float(p.x), y_m=float(p.y),
        yaw_rad=quaternion_yaw(float(q.x), float(q.y), float(q.z), float(q.w)),
        v_mps=float(tw.linear.x), w_radps=float(tw.angular.z))
