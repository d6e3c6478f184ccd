"""Bus benchmark: one-way latency of pose streams between two processes on loopback.

Usage::

    .venv/bin/python bench/bench_bus.py                 # everything, 3 runs of 3 s each
    .venv/bin/python bench/bench_bus.py --runs 5 --duration-s 4
    .venv/bin/python bench/bench_bus.py --only topology

Measured, each in fresh processes (a publisher node and a receiver node, both Zenoh peers):

- streams at 100 Hz and 1 kHz, three receive paths:
  ``bare``: raw ``put()`` of 16 bytes (seq, time) and a Python callback that stamps arrival;
  ``stack@1k``: `PosePublisher.put(PoseSample)` -> `PoseSubscriber.drain()` polled at 1 kHz (the
  control tick) -> `ReferenceHistory.insert()`: the latency the control loop actually sees;
  ``stack@10k``: the same polled at 10 kHz (the poll wait mostly removed).
  One-way latency = receive time - source time, both from the same host clock
  (`time.time()` for bare, `RunClock` anchored on it for the stack): p50, p99, max.
  The receiver's per-sample cost: `drain()` per sample (try_recv + decode_pose + validate + link
  log), `decode_pose` alone, and `ReferenceHistory.insert`.
- topology (bus/session.py's choice): two nodes each publishing 100 Hz to the other (bare path),
  (a) both peers connected to an `EmbeddedRouter` hosted by this process, (b) pure peers, B given
  A's endpoint. p50 both ways.

Every figure is the median over runs of the per-run statistic. Numbers, not assertions.
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import signal
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bus.clock import RunClock  # noqa: E402
from bus.config import BusSettings  # noqa: E402
from bus.keys import RunKeys  # noqa: E402
from bus.messages import PoseSample, decode_pose, encode  # noqa: E402
from bus.session import EmbeddedRouter, open_session, session_locators  # noqa: E402
from bus.subscription import PosePublisher, PoseSubscriber  # noqa: E402

_BARE = struct.Struct("<qd")


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _stats(x: list[float]) -> dict[str, float]:
    if not x:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    a = np.asarray(x)
    return {"n": int(a.size), "p50": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


# --------------------------------------------------------------------------- child node


def node(args: argparse.Namespace) -> int:
    """One process: publish `--name`'s stream at `--rate-hz`, receive `--peer`'s stream."""
    import zenoh

    from agents.config import ReconstructionOptions
    from agents.delayed_reference import PositionSample, ReferenceHistory

    sys.setswitchinterval(0.0005)
    keys = RunKeys(args.run_id)
    clock = RunClock(args.epoch)
    settings = BusSettings(
        mode="peer", connect=args.connect, adminspace=args.adminspace,
        listen=[args.listen] if args.listen else None, gossip=not args.no_gossip,
    )
    lat: list[float] = []
    drain_cost: list[float] = []
    decode_cost: list[float] = []
    insert_cost: list[float] = []
    with open_session(settings) as s:
        if args.adminspace:
            _say("LOCATOR " + ",".join(session_locators(s)))
        pub = None
        if args.rate_hz > 0:
            if args.mode == "bare":
                pub = s.declare_publisher(keys.pose(args.name), express=True)
            else:
                pub = PosePublisher(s, keys.pose(args.name))
        sub = None
        if args.peer:
            if args.mode == "bare":
                def on_sample(sample: zenoh.Sample) -> None:
                    t = time.time()
                    _, t_src = _BARE.unpack(sample.payload.to_bytes())
                    lat.append(t - t_src)
                sub = s.declare_subscriber(keys.pose(args.peer), on_sample)
            else:
                sub = PoseSubscriber(s, keys.pose(args.peer), args.peer, clock=clock,
                                     fifo_capacity=4096, log=False)
        history = ReferenceHistory(ReconstructionOptions(capacity=4096))
        if pub is not None:
            def matched() -> bool:
                if args.mode == "bare":
                    return bool(pub.matching_status.matching)
                return pub.has_subscribers()

            deadline = time.monotonic() + 10.0
            while not matched() and time.monotonic() < deadline:
                time.sleep(0.002)
        _say("READY")
        t_end = time.monotonic() + args.duration_s
        pub_period = 1.0 / args.rate_hz if args.rate_hz > 0 else float("inf")
        poll_period = 1.0 / args.poll_hz
        next_pub = time.monotonic()
        next_poll = time.monotonic()
        seq = 0
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            if pub is not None and now >= next_pub:
                if args.mode == "bare":
                    pub.put(_BARE.pack(seq, time.time()))
                else:
                    pub.put(PoseSample(car_id=args.name, seq=seq, t_source_s=clock.now(),
                                       x_m=0.0, y_m=float(seq)))
                seq += 1
                next_pub += pub_period
            if sub is not None and args.mode != "bare" and now >= next_poll:
                t0 = time.perf_counter()
                got = sub.drain(clock.now())
                t1 = time.perf_counter()
                if got:
                    drain_cost.append((t1 - t0) / len(got))
                for r in got:
                    lat.append(r.t_receive_s - r.t_source_s)
                    payload = encode(r.pose)
                    t2 = time.perf_counter()
                    decode_pose(payload, args.peer, None, None)
                    t3 = time.perf_counter()
                    history.insert(PositionSample(r.seq, r.t_source_s, r.t_receive_s,
                                                  r.x_m, r.y_m))
                    insert_cost.append(time.perf_counter() - t3)
                    decode_cost.append(t3 - t2)
                next_poll += poll_period
                if next_poll < now:
                    next_poll = now + poll_period
            wake = min(next_pub if pub is not None else t_end,
                       next_poll if (sub is not None and args.mode != "bare") else t_end, t_end)
            delay = wake - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if pub is not None:
            pub.undeclare() if args.mode == "bare" else pub.close()
        # Let the last samples in flight land before closing.
        if sub is not None and args.mode != "bare":
            sub.close()
        elif sub is not None:
            time.sleep(0.05)
            sub.undeclare()
    _say("RESULT " + json.dumps({
        "name": args.name, "sent": seq, "latency": _stats(lat), "drain": _stats(drain_cost),
        "decode": _stats(decode_cost), "insert": _stats(insert_cost),
    }))
    return 0


# --------------------------------------------------------------------------- parent


class Child:
    """A node subprocess in its own process group."""

    def __init__(self, argv: list[str]) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--role", "node", *argv],
            stdout=subprocess.PIPE, text=True, start_new_session=True, env=env, cwd=ROOT,
        )
        self._sel = selectors.DefaultSelector()
        assert self.proc.stdout is not None
        self._sel.register(self.proc.stdout, selectors.EVENT_READ)

    def line(self, prefix: str, timeout_s: float) -> str:
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self._sel.select(timeout=deadline - time.monotonic()):
                continue
            text = self.proc.stdout.readline()
            if not text:
                break
            if text.startswith(prefix):
                return text[len(prefix):].strip()
        raise RuntimeError(f"node: no {prefix!r} line (exit code {self.proc.poll()})")

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait(timeout=5)
        self._sel.close()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def run_pair(a_args: list[str], b_args: list[str], duration_s: float,
             router: EmbeddedRouter | None, a_listen_first: bool = False) -> list[dict]:
    """Start nodes A and B, wait for both results. (b) topology: B connects to A's locator."""
    children: list[Child] = []
    try:
        if router is not None:
            conn = ["--connect", router.endpoint]
            a = Child([*a_args, *conn])
            children.append(a)
            b = Child([*b_args, *conn])
            children.append(b)
        else:
            a = Child([*a_args, "--listen", "tcp/127.0.0.1:0", "--adminspace", "--no-gossip"])
            children.append(a)
            locator = a.line("LOCATOR ", 15.0).split(",")[0]
            b = Child([*b_args, "--connect", locator, "--no-gossip"])
            children.append(b)
        return [json.loads(c.line("RESULT ", duration_s + 30.0)) for c in children]
    finally:
        for c in children:
            c.kill()


def common(run_id: str, epoch: float, duration_s: float) -> list[str]:
    return ["--run-id", run_id, "--epoch", repr(epoch), "--duration-s", str(duration_s)]


def bench_streams(runs: int, duration_s: float) -> None:
    print("\n== pose streams, A -> B, two processes, peers via embedded router ==")
    print("latency = receive - source (ms); costs per sample (us); median over runs")
    table: dict[tuple[float, str], list[dict]] = {}
    with EmbeddedRouter() as router:
        for rate in (100.0, 1000.0):
            for label, mode, poll in (("bare", "bare", 1000.0), ("stack@1k", "stack", 1000.0),
                                      ("stack@10k", "stack", 10000.0)):
                for i in range(runs):
                    run_id = f"bench-{int(rate)}-{mode}-{int(poll)}-{i}"
                    base = common(run_id, time.time(), duration_s) + ["--mode", mode,
                                                                      "--poll-hz", str(poll)]
                    res = run_pair(["--name", "A", "--rate-hz", str(rate), *base],
                                   ["--name", "B", "--peer", "A", "--rate-hz", "0", *base],
                                   duration_s, router)
                    table.setdefault((rate, label), []).append(res[1])
    med = statistics.median
    rows = []
    for (rate, label), results in table.items():
        lat = [r["latency"] for r in results]
        n = med(x["n"] for x in lat)
        p50, p99, mx = (med(x[k] for x in lat) * 1e3 for k in ("p50", "p99", "max"))
        cost = ""
        if label != "bare":
            d, dec, ins = (med(r[k]["p50"] for r in results) * 1e6
                           for k in ("drain", "decode", "insert"))
            cost = f"drain {d:6.1f}  decode {dec:5.1f}  insert {ins:5.1f}"
        rows.append((rate, label, p50))
        print(f"{rate:6.0f} Hz {label:9s} n={n:6.0f}  p50 {p50:7.3f}  p99 {p99:7.3f}  "
              f"max {mx:7.3f}  {cost}")
    for rate in (100.0, 1000.0):
        bare = next(p for r, lab, p in rows if r == rate and lab == "bare")
        for r, lab, p in rows:
            if r == rate and lab != "bare":
                print(f"{rate:6.0f} Hz p50 ratio {lab} / bare = {p / bare:.2f}")


def bench_topology(runs: int, duration_s: float) -> None:
    print("\n== topology: A <-> B, 100 Hz each way, bare path; one-way p50 (ms) ==")
    results: dict[str, list[tuple[float, float]]] = {"a_router": [], "b_peers": []}
    with EmbeddedRouter() as router:
        for i in range(runs):
            for name, r in (("a_router", router), ("b_peers", None)):
                base = common(f"topo-{name.replace('_', '-')}-{i}", time.time(), duration_s)
                base += ["--mode", "bare", "--rate-hz", "100"]
                res = run_pair(["--name", "A", "--peer", "B", *base],
                               ["--name", "B", "--peer", "A", *base], duration_s, r)
                by = {x["name"]: x["latency"]["p50"] for x in res}
                results[name].append((by["B"], by["A"]))  # B receives A->B
    for name, vals in results.items():
        ab = statistics.median(v[0] for v in vals) * 1e3
        ba = statistics.median(v[1] for v in vals) * 1e3
        spread = (max(v[0] for v in vals) - min(v[0] for v in vals)) * 1e3
        print(f"{name:9s} A->B p50 {ab:.3f} ms  B->A p50 {ba:.3f} ms  "
              f"(A->B range over runs {spread:.3f} ms, {len(vals)} runs)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--role", choices=("bench", "node"), default="bench")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--duration-s", type=float, default=3.0)
    p.add_argument("--only", choices=("streams", "topology"))
    # node options
    p.add_argument("--name", default="A")
    p.add_argument("--peer", default="")
    p.add_argument("--rate-hz", type=float, default=100.0)
    p.add_argument("--poll-hz", type=float, default=1000.0)
    p.add_argument("--mode", choices=("bare", "stack"), default="stack")
    p.add_argument("--run-id", default="bench")
    p.add_argument("--epoch", type=float, default=0.0)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", default="")
    p.add_argument("--adminspace", action="store_true")
    p.add_argument("--no-gossip", action="store_true")
    args = p.parse_args(argv)
    if args.role == "node":
        return node(args)
    print(f"bench_bus: {args.runs} runs x {args.duration_s} s per configuration, "
          f"{os.cpu_count()} CPUs")
    if args.only in (None, "streams"):
        bench_streams(args.runs, args.duration_s)
    if args.only in (None, "topology"):
        bench_topology(args.runs, args.duration_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
