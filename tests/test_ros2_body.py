"""The robot body's arithmetic (formation/ros2/body.py) without a bus: the pose carried forward
by the commands sent, against the unicycle's closed-form arc, and the speed bounds of the
commanded speed."""

from __future__ import annotations

import math

import numpy as np

from agents.config import ActuatorLimits, InitialState
from formation.ros2.body import CommandTrack, RobotPlant


def _arc(x: float, y: float, yaw: float, v: float, w: float, t: float
         ) -> tuple[float, float, float]:
    """The exact unicycle motion at constant (v, w) for t seconds."""
    th = yaw + w * t
    return (x + v / w * (math.sin(th) - math.sin(yaw)),
            y - v / w * (math.cos(th) - math.cos(yaw)), th)


def test_pose_follows_the_commands_sent_since_the_odometry() -> None:
    track = CommandTrack()
    for k in range(1000):  # 1 kHz: v = 1 m/s, w = 0.5 rad/s over [0, 1) s
        track.sent(k * 1e-3, 1.0, 0.5)
    start = (0.2, -0.1, 0.3)
    want = _arc(*start, 1.0, 0.5, 0.6)
    # an odometry that arrived at t = 0.4 s, reporting a twist the robot no longer has
    got = track.pose_at(0.4, start, (9.0, -9.0), 1.0)
    assert np.allclose(got, want, atol=1e-12)
    # evaluated tick by tick from the same origin, it ends where one evaluation does
    for k in range(401, 1001):
        step = track.pose_at(0.4, start, (9.0, -9.0), k * 1e-3)
    assert np.allclose(step, got, atol=1e-12)


def test_command_changes_take_effect_when_sent() -> None:
    track = CommandTrack()
    track.sent(0.0, 1.0, 0.0)  # straight along +x ...
    track.sent(0.5, 0.0, 0.0)  # ... then at rest from t = 0.5 s
    assert np.allclose(track.pose_at(0.1, (0.0, 0.0, 0.0), (5.0, 0.0), 2.0), (0.4, 0.0, 0.0),
                       atol=1e-12)


def test_before_any_command_the_odometry_twist_carries_the_pose() -> None:
    got = CommandTrack().pose_at(1.0, (0.0, 0.0, 0.0), (2.0, 1.0), 1.1)
    assert np.allclose(got, _arc(0.0, 0.0, 0.0, 2.0, 1.0, 0.1), atol=1e-12)


def test_commanded_speed_never_exceeds_v_max_either_way() -> None:
    plant = RobotPlant(ActuatorLimits(v_max_mps=3.0), InitialState(0.0, 0.0, 0.0, 0.0))
    for _ in range(100):
        plant.advance(np.array([-500.0, 0.0]), 1e-3)
        assert -3.0 <= plant.command()[0] <= 3.0
    assert plant.state[3] == -3.0
    for _ in range(100):
        plant.advance(np.array([500.0, 0.0]), 1e-3)
        assert -3.0 <= plant.command()[0] <= 3.0
    assert plant.state[3] == 3.0
    floor = RobotPlant(ActuatorLimits(v_min_mps=0.0, v_max_mps=1.0),
                       InitialState(0.0, 0.0, 0.0, 0.0))
    floor.advance(np.array([-50.0, 0.0]), 0.1)
    assert floor.state[3] == 0.0
