"""A small bus peer that integration tests start as a subprocess.

Roles
-----
publish : hold a liveliness token and publish pose samples of ``--car`` at ``--rate-hz``.
subscribe : drain the pose subscription of ``--car`` each millisecond (and watch liveliness).
token : hold a liveliness token and idle.

Every role prints ``READY`` (flushed) once its session is open and its token declared, then runs
until SIGINT/SIGTERM (or ``--count`` samples), closes its session and exits with code 0. The
subscriber prints ``RECV <seq> <latency_s>`` lines and a final ``DONE <n>`` line.
"""

from __future__ import annotations

import argparse
import sys
import time

from bus.clock import RunClock
from bus.config import BusSettings
from bus.keys import RunKeys
from bus.liveliness import LivelinessWatcher, declare_car_token
from bus.messages import PoseSample
from bus.session import install_signal_handlers, open_session
from bus.subscription import PosePublisher, PoseSubscriber
from formation.settings import load_settings


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("role", choices=("publish", "subscribe", "token"))
    parser.add_argument("--connect", required=True, help="router endpoint tcp/127.0.0.1:PORT")
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--car", required=True)
    parser.add_argument("--epoch", type=float, required=True, help="run epoch, UNIX s")
    parser.add_argument("--rate-hz", type=float, default=100.0)
    parser.add_argument("--count", type=int, default=0, help="samples to publish (0: forever)")
    parser.add_argument("--start-seq", type=int, default=0)
    parser.add_argument("--x-m", type=float, default=0.0, help="x of every published sample")
    parser.add_argument("--wait-subscriber-s", type=float, default=0.0)
    parser.add_argument("--progress-every", type=int, default=0, help="print PROGRESS <n>")
    parser.add_argument("--env-settings", action="store_true",
                        help="apply the FORMATION_ZENOH_* environment (formation.settings)")
    args = parser.parse_args(argv)

    stop = install_signal_handlers()
    keys = RunKeys(args.run_id)
    clock = RunClock(args.epoch)
    settings = BusSettings(mode="peer", connect=[args.connect])
    if args.env_settings:
        settings = load_settings().bus_settings(settings)
    with open_session(settings) as session:
        token = None if args.role == "subscribe" else declare_car_token(session, keys, args.car)
        if args.role == "publish":
            pub = PosePublisher(session, keys.pose(args.car))
            if args.wait_subscriber_s > 0 and not pub.wait_for_subscribers(args.wait_subscriber_s):
                _say("NO-SUBSCRIBER")
            _say("READY")
            period = 1.0 / args.rate_hz
            seq = args.start_seq
            next_t = time.monotonic()
            sent = 0
            while not stop and (args.count == 0 or sent < args.count):
                t = clock.now()
                pub.put(PoseSample(car_id=args.car, seq=seq, t_source_s=t, x_m=args.x_m,
                                   y_m=float(seq)))
                seq += 1
                sent += 1
                if args.progress_every and sent % args.progress_every == 0:
                    _say(f"PROGRESS {sent}")
                next_t += period
                stop.wait(max(0.0, next_t - time.monotonic()))
            pub.close()
            _say(f"SENT {sent}")
        elif args.role == "subscribe":
            sub = PoseSubscriber(session, keys.pose(args.car), args.car, clock=clock)
            watcher = LivelinessWatcher(session, keys)
            _say("READY")
            n = 0
            while not stop:
                for r in sub.drain():
                    n += 1
                    _say(f"RECV {r.seq} {r.t_receive_s - r.t_source_s:.6f}")
                watcher.poll()
                stop.wait(0.001)
            watcher.close()
            sub.close()
            _say(f"DONE {n}")
        else:
            _say("READY")
            while not stop:
                stop.wait(0.05)
        if token is not None:
            token.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
