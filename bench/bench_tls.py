"""TLS benchmark: one-way pose latency through the secure router against plain tcp.

Usage::

    .venv/bin/python -m bench.bench_tls                    # 3 runs of 5 s per profile, 100 Hz
    .venv/bin/python -m bench.bench_tls --runs 5 --duration-s 8 --rate-hz 1000

Each run starts a router process and two client processes (a publisher in L's name, a subscriber
holding F1's identity), all on 127.0.0.1:

- ``plain``: ``formation router --listen tcp/127.0.0.1:0``, clients over tcp;
- ``tls``: the secure profile as ``formation run --secure`` uses it: ``formation router --listen
  tls/127.0.0.1:0 --pki DIR --scenario paper.toml`` (mutual TLS, the run's access control, the
  denial log), clients with their own certificates;
- ``tls-nolog``: the same router with ``--no-log-denials`` (Zenoh's access-control trace log,
  one line per routed message, not read): what TLS and the access control cost by themselves.

The publisher puts 16 bytes (sequence number, ``time.time()``) on L's pose key at the pose rate;
the subscriber's callback stamps the arrival with the same host clock. One-way latency = arrival
- source time: p50 and p99 per run; the figure is the median over runs, and the ratio tls /
plain of those medians (the issue's goal: <= 1.2). The profiles alternate run by run so a change
in the machine's load hits both. Numbers, not assertions.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bus.config import BusSettings  # noqa: E402
from bus.keys import RunKeys  # noqa: E402
from bus.session import open_session  # noqa: E402

PAPER = ROOT / "scenarios" / "paper.toml"
READY = "formation router listening on "
_BARE = struct.Struct("<qd")
RUN_ID = "bench-tls"


def _settings(endpoint: str, pki: str | None, name: str) -> BusSettings:
    tls = None
    if pki:
        from formation.secure.profile import tls_files

        tls = tls_files(pki, name)
    return BusSettings(mode="client", connect=[endpoint], tls=tls)


def node(args: argparse.Namespace) -> int:
    """A child: ``pub`` puts at the rate for the duration; ``sub`` prints its latencies (JSON)."""
    keys = RunKeys(RUN_ID)
    sys.setswitchinterval(0.0005)
    lat: list[float] = []
    name = "L" if args.node == "pub" else "F1"
    with open_session(_settings(args.endpoint, args.pki, name)) as s:
        if args.node == "sub":
            def on_sample(sample: object) -> None:
                t = time.time()
                _, t_src = _BARE.unpack(sample.payload.to_bytes())  # type: ignore[attr-defined]
                lat.append(t - t_src)

            sub = s.declare_subscriber(keys.pose("L"), on_sample)
            print("READY", flush=True)
            sys.stdin.readline()  # the parent says when the publisher is done
            time.sleep(0.2)
            sub.undeclare()
            print(json.dumps(lat), flush=True)
            return 0
        pub = s.declare_publisher(keys.pose("L"), express=True)
        deadline = time.monotonic() + 10.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.002)
        period, seq = 1.0 / args.rate_hz, 0
        t_next = time.monotonic()
        t_end = t_next + args.duration_s
        while t_next < t_end:
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pub.put(_BARE.pack(seq, time.time()))
            seq += 1
            t_next += period
        pub.undeclare()
    return 0


def _router(profile: str, pki: Path, log: Path) -> tuple[subprocess.Popen[bytes], str]:
    cmd = [sys.executable, "-m", "formation", "router"]
    if profile.startswith("tls"):
        cmd += ["--listen", "tls/127.0.0.1:0", "--pki", str(pki), "--scenario", str(PAPER)]
        if profile == "tls-nolog":
            cmd.append("--no-log-denials")
    else:
        cmd += ["--listen", "tcp/127.0.0.1:0"]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        for line in log.read_text(errors="replace").splitlines():
            if line.startswith(READY):
                return proc, line[len(READY):].strip()
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"router did not start: {log.read_text()}")


def _end(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def one_run(profile: str, pki: Path, work: Path, args: argparse.Namespace) -> dict[str, float]:
    router, endpoint = _router(profile, pki, work / f"router-{profile}.log")
    base = [sys.executable, str(Path(__file__).resolve()), "--endpoint", endpoint,
            "--rate-hz", str(args.rate_hz), "--duration-s", str(args.duration_s)]
    if profile.startswith("tls"):
        base += ["--pki", str(pki)]
    sub = pub = None
    try:
        sub = subprocess.Popen([*base, "--node", "sub"], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)
        assert sub.stdout is not None and sub.stdin is not None
        assert sub.stdout.readline().strip() == "READY"
        pub = subprocess.Popen([*base, "--node", "pub"])
        pub.wait(timeout=args.duration_s + 60)
        sub.stdin.write("done\n")
        sub.stdin.flush()
        lat = np.asarray(json.loads(sub.stdout.readline()))
        sub.wait(timeout=30)
    finally:
        for p in (pub, sub):
            if p is not None:
                _end(p)  # type: ignore[arg-type]
        _end(router)
    expected = int(args.rate_hz * args.duration_s)
    return {"n": int(lat.size), "expected": expected,
            "p50_ms": 1e3 * float(np.median(lat)) if lat.size else float("nan"),
            "p99_ms": 1e3 * float(np.percentile(lat, 99)) if lat.size else float("nan")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--duration-s", type=float, default=5.0)
    p.add_argument("--rate-hz", type=float, default=100.0)
    p.add_argument("--node", choices=("pub", "sub"), default=None)
    p.add_argument("--endpoint", default=None)
    p.add_argument("--pki", default=None)
    args = p.parse_args(argv)
    if args.node:
        return node(args)
    from formation.secure.pki import init_pki

    profiles = ("plain", "tls", "tls-nolog")
    results: dict[str, list[dict[str, float]]] = {p: [] for p in profiles}
    with tempfile.TemporaryDirectory(prefix="bench-tls-") as tmp:
        work = Path(tmp)
        pki = work / "pki"
        init_pki(pki, ["L", "F1"])
        for i in range(args.runs):
            for profile in (profiles if i % 2 == 0 else profiles[::-1]):
                r = one_run(profile, pki, work, args)
                results[profile].append(r)
                print(f"run {i + 1} {profile:>9}: n {r['n']}/{r['expected']}  "
                      f"p50 {r['p50_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms", flush=True)
    med = {prof: {k: statistics.median(r[k] for r in rs) for k in ("p50_ms", "p99_ms")}
           for prof, rs in results.items()}
    print(f"\n{args.rate_hz:g} Hz, {args.runs} runs of {args.duration_s:g} s, medians "
          f"(load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f})")
    for prof in profiles:
        ratio = ""
        if prof != "plain":
            ratio = (f"  ratio to plain: p50 {med[prof]['p50_ms'] / med['plain']['p50_ms']:.2f}"
                     f"  p99 {med[prof]['p99_ms'] / med['plain']['p99_ms']:.2f}  (goal <= 1.2)")
        print(f"{prof:>9}: p50 {med[prof]['p50_ms']:.3f} ms  p99 {med[prof]['p99_ms']:.3f} ms"
              + ratio)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
