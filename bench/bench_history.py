"""Micro-benchmark of agents/delayed_reference.py and the fit-window trade-off.

Run: .venv/bin/python -m bench.bench_history

Prints, for several runs, the median and p99 (microseconds) of
- ``insert`` of in-order 100 Hz samples into a full history (eviction included),
- ``evaluate`` at 1 kHz ticks at t - T (T = 0.5 s) with a sample inserted every 10th tick
  (the real pattern: the cached fit is recomputed when the sample set in the window changes),
- ``evaluate`` with the cache defeated (every call refits), and numpy alternatives for the fit
  (numpy.linalg.lstsq on the Vandermonde matrix; numpy normal equations + numpy.linalg.solve),
and the window trade-off: noise RMS of p and dp per 1 mm of sample noise, and the bias on a
circle of radius 4 m at 0.5 rad/s, versus half_window_s (and linear interpolation).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from agents.config import ReconstructionOptions
from agents.delayed_reference import PositionSample, ReferenceHistory

DT = 0.01  # s, 100 Hz publication
TICK = 0.001  # s, 1 kHz control
T_DELAY = 0.5  # s
R, W = 4.0, 0.5  # circle radius m, rate rad/s


def circle(t: float) -> tuple[float, float, float, float]:
    return (R * math.cos(W * t), R * math.sin(W * t), -R * W * math.sin(W * t),
            R * W * math.cos(W * t))


def stats_us(ns: list[int]) -> tuple[float, float]:
    a = np.asarray(ns, dtype=float) / 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def run_timing(run: int) -> dict[str, tuple[float, float]]:
    opts = ReconstructionOptions()
    h = ReferenceHistory(opts)
    seq = 0
    t_pub = 0.0
    for _ in range(opts.capacity):  # fill so every insert evicts
        x, y, _, _ = circle(t_pub)
        h.insert(PositionSample(seq, t_pub, t_pub, x, y))
        seq += 1
        t_pub += DT
    pc = time.perf_counter_ns
    ins: list[int] = []
    ev: list[int] = []
    t = t_pub
    for k in range(20000):
        t += TICK
        if k % 10 == 0:
            x, y, _, _ = circle(t_pub)
            s = PositionSample(seq, t_pub, t_pub, x, y)
            a = pc()
            h.insert(s)
            ins.append(pc() - a)
            seq += 1
            t_pub += DT
        a = pc()
        h.evaluate(t - T_DELAY)
        ev.append(pc() - a)
    refit: list[int] = []
    for k in range(3000):
        h._cache_key = None  # defeat the cache: the cost of a full fit
        a = pc()
        h.evaluate(t - T_DELAY - k * 1e-4)
        refit.append(pc() - a)
    # numpy alternatives on the same 10-11 samples
    ts = np.arange(11) * DT
    xy = np.array([circle(v)[:2] for v in ts])
    pw = np.arange(7)
    hank = np.add.outer(np.arange(4), np.arange(4))
    lst: list[int] = []
    ne: list[int] = []
    for _ in range(3000):
        a = pc()
        tau = (ts - 0.05) / 0.05
        np.linalg.lstsq(np.vander(tau, 4, increasing=True), xy, rcond=None)
        lst.append(pc() - a)
        a = pc()
        tau = (ts - 0.05) / 0.05
        V = tau[:, None] ** pw
        np.linalg.solve(V.sum(axis=0)[hank], V[:, :4].T @ xy)
        ne.append(pc() - a)
    return {"insert": stats_us(ins), "evaluate (1 kHz, real pattern)": stats_us(ev),
            "evaluate, cache defeated (full fit)": stats_us(refit),
            "numpy lstsq fit only": stats_us(lst),
            "numpy normal eq + solve, fit only": stats_us(ne)}


def window_tradeoff(rng: np.random.Generator) -> None:
    sigma = 1e-3  # m
    print("\nwindow trade-off: cubic fit, 100 Hz samples, query midway in random phase")
    print(f"  noise: RMS error per {sigma * 1e3:.0f} mm sample noise (zero path); bias: max error "
          f"on circle R={R} m at {W} rad/s, noise-free")
    print(f"  {'half_window_s':>14} {'noise p mm':>11} {'noise dp mm/s':>14} "
          f"{'bias p um':>10} {'bias dp um/s':>13}")
    times = np.arange(0, 1001) * DT
    clean = [circle(float(v)) for v in times]
    queries = rng.uniform(2.0, 8.0, 400)
    for hw in (0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2):
        opts = replace(ReconstructionOptions(), half_window_s=hw)
        hb = ReferenceHistory(opts)
        hn = ReferenceHistory(opts)
        noise = rng.normal(0.0, sigma, (times.size, 2))
        for i, v in enumerate(times):
            x, y = clean[i][0], clean[i][1]
            hb.insert(PositionSample(i, float(v), float(v), x, y))
            hn.insert(PositionSample(i, float(v), float(v), float(noise[i, 0]),
                                     float(noise[i, 1])))
        bp = bdp = 0.0
        npp = []
        ndp = []
        for q in queries:
            r = hb.evaluate(float(q))
            x, y, dx, dy = circle(float(q))
            bp = max(bp, math.hypot(r.p[0] - x, r.p[1] - y))
            bdp = max(bdp, math.hypot(r.dp[0] - dx, r.dp[1] - dy))
            rn = hn.evaluate(float(q))
            npp.append(float(rn.p @ rn.p))
            ndp.append(float(rn.dp @ rn.dp))
        print(f"  {hw:>14.3f} {math.sqrt(np.mean(npp)) * 1e3:>11.3f} "
              f"{math.sqrt(np.mean(ndp)) * 1e3:>14.1f} {bp * 1e6:>10.4f} {bdp * 1e6:>13.3f}")
    # linear interpolation between the bracketing samples, for comparison
    noise = rng.normal(0.0, sigma, (times.size, 2))
    bp = bdp = 0.0
    npp = []
    ndp = []
    for q in queries:
        i = int(np.searchsorted(times, q)) - 1
        s = (q - times[i]) / DT
        a, b = clean[i], clean[i + 1]
        x, y, dx, dy = circle(float(q))
        bp = max(bp, math.hypot(a[0] + s * (b[0] - a[0]) - x, a[1] + s * (b[1] - a[1]) - y))
        bdp = max(bdp, math.hypot((b[0] - a[0]) / DT - dx, (b[1] - a[1]) / DT - dy))
        pn = noise[i] + s * (noise[i + 1] - noise[i])
        npp.append(float(pn @ pn))
        dn = (noise[i + 1] - noise[i]) / DT
        ndp.append(float(dn @ dn))
    print(f"  {'linear interp':>14} {math.sqrt(np.mean(npp)) * 1e3:>11.3f} "
          f"{math.sqrt(np.mean(ndp)) * 1e3:>14.1f} {bp * 1e6:>10.4f} {bdp * 1e6:>13.3f}")


def extrapolation_error() -> None:
    print("\nstale extrapolation on the circle (noise-free), default options: error vs stale_for_s")
    h = ReferenceHistory(ReconstructionOptions())
    for i in range(300):
        t = i * DT
        x, y, _, _ = circle(t)
        h.insert(PositionSample(i, t, t, x, y))
    t_new = 299 * DT
    print(f"  {'stale_for_s':>11} {'|p| err mm':>12} {'|dp| err mm/s':>14}")
    for s in (0.01, 0.05, 0.1, 0.2):
        r = h.evaluate(t_new + s)
        x, y, dx, dy = circle(t_new + s)
        print(f"  {s:>11.2f} {math.hypot(r.p[0] - x, r.p[1] - y) * 1e3:>12.4f} "
              f"{math.hypot(r.dp[0] - dx, r.dp[1] - dy) * 1e3:>14.4f}")


def main() -> None:
    print("agents/delayed_reference.py timings, microseconds (median / p99)")
    for run in range(3):
        res = run_timing(run)
        print(f"run {run}:")
        for name, (med, p99) in res.items():
            print(f"  {name:<38} median {med:7.2f}   p99 {p99:7.2f}")
    window_tradeoff(np.random.default_rng(7))
    extrapolation_error()


if __name__ == "__main__":
    main()
