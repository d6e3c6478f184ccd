"""Cost of the ROS 2 view per publish instant, and of a robot body's Twist per tick.

Times what a car process adds to its loop with ``--ros2`` (`formation.ros2.view.Ros2View
.publish`: PoseStamped, Odometry and TFMessage encoded with rosbags and put on a session with no
subscriber) and with a ROS 2 body (one Twist encoded and put per tick). Prints median and p99
in microseconds. Run it on a quiet machine:

    .venv/bin/python -m bench.bench_ros2 [--n 5000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bus.session import EmbeddedRouter, open_session
from formation.ros2 import messages as msg
from formation.ros2.node import RosNode
from formation.ros2.view import Ros2View


def _stats(name: str, samples: list[float]) -> None:
    a = np.asarray(samples) * 1e6
    print(f"{name:28s} median {np.median(a):8.1f} us   p99 {np.percentile(a, 99):8.1f} us")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--n", type=int, default=5000)
    args = p.parse_args(argv)
    with EmbeddedRouter() as router, open_session(router.peer_settings()) as s:
        view = Ros2View(s, "F1", 0, "formation")
        view.start(time.time())
        node = RosNode(s, 0, "robot1", "bench")
        cmd = node.publisher("cmd_vel", msg.TWIST)
        state = np.array([1.0, 2.0, 0.3, 0.4])
        v, t = [], []
        for k in range(args.n):
            t0 = time.perf_counter()
            view.publish(k * 0.01, state, 0.1)
            t1 = time.perf_counter()
            cmd.put(msg.encode_twist(0.4, 0.1))
            t2 = time.perf_counter()
            v.append(t1 - t0)
            t.append(t2 - t1)
        _stats("view (3 messages)", v)
        _stats("body Twist", t)
        view.close()
        node.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
