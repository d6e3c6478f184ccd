"""Cost of one follower control tick: reconstruction + observer + law + plant step.

Runs a follower ``Car`` on a circle reference fed with exact 100 Hz samples (as the harness
would deliver them), times ``Car.tick`` (history evaluate, FollowerController.step, plant
RK4; the telemetry row, ``TickRecord.row``, is not timed) and, separately, its parts. Prints
median and p99 in microseconds over several runs, then the top of a cProfile of the tick.

    .venv/bin/python bench/bench_tick.py [--ticks 20000] [--runs 5]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import math
import pstats
import time

import numpy as np

from agents.car import Car
from agents.config import CarConfig, InitialState
from agents.delayed_reference import PositionSample

R, W, T = 4.0, 0.5, 0.5  # circle radius m, rate rad/s, delay s


def _circle(t: float) -> tuple[float, float]:
    return R * math.cos(W * t), R * math.sin(W * t)


def _make_car() -> Car:
    x, y = _circle(-T)
    cfg = CarConfig(
        car_id="f1", role="follower", follows="leader", delay_s=T,
        initial=InitialState(x, y, -T * W + math.pi / 2, R * W),
    )
    car = Car(cfg, None, np.random.default_rng(0))
    for j in range(-100, 1):
        t = j / 100.0
        car.receive(PositionSample(j + 100, t, t, *_circle(t)))
    car.start(0.0)
    return car


def run_once(ticks: int, dt: float = 1e-3) -> np.ndarray:
    """Per-tick wall times (s) of ``ticks`` follower ticks, with 100 Hz deliveries."""
    car = _make_car()
    seq = 1000
    out = np.empty(ticks)
    clock = time.perf_counter
    for k in range(ticks):
        t = k * dt
        if k % 10 == 0:  # a 100 Hz sample arrives (outside the timed tick)
            car.receive(PositionSample(seq, t, t, *_circle(t)))
            seq += 1
        t0 = clock()
        car.tick(t, dt, 1)
        out[k] = clock() - t0
    return out


def _parts(ticks: int) -> dict[str, float]:
    """Median cost (us) of the tick's parts, timed in isolation on a warmed-up car."""
    car = _make_car()
    for k in range(2000):
        t = k * 1e-3
        if k % 10 == 0:
            car.receive(PositionSample(5000 + k, t, t, *_circle(t)))
        car.tick(t, 1e-3, 1)
    t = 2.0
    hist, ctl, plant = car.history, car.controller, car.plant
    y = plant.position
    ref = hist.evaluate(t - T)  # type: ignore[union-attr]
    res: dict[str, float] = {}
    clock = time.perf_counter

    def med(fn) -> float:
        xs = []
        for _ in range(ticks):
            t0 = clock()
            fn()
            xs.append(clock() - t0)
        return float(np.median(xs)) * 1e6

    res["history.evaluate"] = med(lambda: hist.evaluate(t - T))  # type: ignore[union-attr]
    tt = [t]

    def ctl_step() -> None:
        tt[0] += 1e-3
        ctl.step(tt[0], 1e-3, y, ref)  # type: ignore[call-arg]

    res["controller.step (observer + law)"] = med(ctl_step)
    res["plant.advance (limits + RK4)"] = med(lambda: plant.advance(np.zeros(2), 1e-3, 1))
    res["sensor.measure"] = med(lambda: car.sensor.measure(y))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    meds, p99s = [], []
    for r in range(args.runs):
        xs = run_once(args.ticks)[1000:] * 1e6
        meds.append(float(np.median(xs)))
        p99s.append(float(np.percentile(xs, 99)))
        print(f"run {r}: follower Car.tick median {meds[-1]:.1f} us, p99 {p99s[-1]:.1f} us")
    print(f"over {args.runs} runs: median of medians {np.median(meds):.1f} us, "
          f"median p99 {np.median(p99s):.1f} us, worst p99 {max(p99s):.1f} us")
    print("parts (median us):")
    for name, v in _parts(5000).items():
        print(f"  {name:36s} {v:6.1f}")
    prof = cProfile.Profile()
    prof.enable()
    run_once(5000)
    prof.disable()
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(12)
    print("profile of 5000 ticks (tottime):")
    print("\n".join(s.getvalue().splitlines()[:32]))


if __name__ == "__main__":
    main()
