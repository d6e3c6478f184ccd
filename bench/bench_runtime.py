"""Runtime benchmarks of distributed runs: real-time loop cost, late ticks, virtual clock.

    .venv/bin/python -m bench.bench_runtime [--only floor|tick|late|virtual] [--duration S]
        [--chains 1,5,10,20] [--rates 1000,250] [--repeat N] [--out DIR] [--merge DIR,DIR]

- ``floor``: the machine's own floor: a bare loop that only sleeps to the 1 kHz grid (no bus, no
  car), time-shared and SCHED_FIFO (if permitted), one and two at once: its late-tick fraction
  (woke a period or more late) and largest lateness. No car loop can do better than this.
- ``tick``: CPU time (user + system, from /proc/<pid>/stat; not wall time) per 1 kHz tick of each
  car process of the paper pair in real time, over the running phase, against the one-process
  tight loop (``agents.harness.simulate``, process CPU time per car-tick). The car process's
  figure holds everything it does per tick (bus drain, tick, telemetry rows and chunks, status
  reports, Zenoh's own threads). With ``--spy`` also what dominates (py-spy, if installed).
- ``late``: the late-tick fraction (formation/analysis/realtime.py: ticks that ran a period or
  more after their deadline) and the largest lag against the chain length (followers 1, 5, 10, 20),
  at 1 kHz and 250 Hz (``--rates``; the publish rate follows a control rate below it), real time,
  ``--repeat`` runs each: a table, ``late.json`` and ``late_ticks.png``. Each line says the
  cars' scheduling and the bus plan (`formation.launch.crowded`); a run that broke (no metrics, a
  car diverged, chunks or final reports missing, a failed exit) is flagged BROKE with what broke,
  and is a cross in the figure, not a point of the line. ``--merge DIR,DIR`` makes one table
  and figure from earlier ``--out`` directories (each timed run stays short).
- ``virtual``: the virtual clock's speed factor (simulated s per wall s over the cars' run,
  from the launcher's progress) against the chain length, and ``virtual_speed.png``.

Chains are scenarios/chain<n>.toml when it exists (chain5, chain20), else chain20.toml's
options (the ones that scale: chain5's law is not string stable, its F10 diverges even in one
process) with n followers; one follower is the paper pair. Every figure depends on the
machine's load: the output starts with ``uptime``; take figures under
``flock /tmp/formation-timing.lock`` and say what else ran.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from agents.config import TimingConfig
from formation.analysis.metrics_file import MetricsFileError, read_metrics
from formation.analysis.metrics_model import DistributedRun

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
CLK_TCK = os.sysconf("SC_CLK_TCK")
PUBLISH_RATE_HZ = TimingConfig().publish_rate_hz  # the option's default, Hz
_SPEED = re.compile(r"sim t = +([-0-9.]+) s, +([0-9.]+) x real time")


def chain_scenario(n: int, rate_hz: float, directory: Path) -> Path:
    """A chain of n followers (chain5.toml's options) at ``rate_hz`` control, written to disk.

    The publish rate is the file's (default ``PUBLISH_RATE_HZ``), or ``rate_hz`` below it
    (a publish instant needs a control tick), so any control rate can be measured.
    """
    shipped = SCENARIOS / f"chain{n}.toml"
    if n == 1:
        text = (SCENARIOS / "paper.toml").read_text()
    elif shipped.exists():
        text = shipped.read_text()
    else:
        text = (SCENARIOS / "chain20.toml").read_text()  # the options that scale
        head = text.split('[[cars]]\nid = "F1"')[0]
        ids = ["L"] + [f"F{i}" for i in range(1, n + 1)]
        text = head.replace('name = "chain20"', f'name = "chain{n}"') + "".join(
            f'[[cars]]\nid = "{ids[i]}"\nrole = "follower"\nfollows = "{ids[i - 1]}"\n\n'
            for i in range(1, n + 1)
        )
    given = re.search(r"(?m)^publish_rate_hz = ([0-9.]+)", text)
    publish = min(rate_hz, float(given.group(1)) if given else PUBLISH_RATE_HZ)  # check_rates
    text = re.sub(r"(?m)^(control|publish)_rate_hz = [0-9.]+.*\n", "", text)
    text = text.replace("[scenario]\n", f"[scenario]\ncontrol_rate_hz = {rate_hz!r}\n"
                        f"publish_rate_hz = {publish!r}\n", 1)
    path = directory / f"chain{n}_{int(rate_hz)}.toml"
    path.write_text(text)
    return path


def _formation(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "formation", *args], cwd=ROOT, text=True,
                          capture_output=True, env={**os.environ, **(env or {})})


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def _uptime() -> str:
    return subprocess.run(["uptime"], text=True, capture_output=True).stdout.strip()


# --------------------------------------------------------------------------- floor
_FLOOR = '''
import os, sys, time
prio, n = int(sys.argv[1]), int(sys.argv[2])
if prio:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError:
        print("refused"); raise SystemExit
t0, late, worst = time.monotonic() + 0.05, 0, 0.0
for k in range(n):
    d = t0 + k * 1e-3 - time.monotonic()
    if d > 0:
        time.sleep(d)
    lat = time.monotonic() - (t0 + k * 1e-3)
    late += lat >= 1e-3
    worst = max(worst, lat)
print(late, worst)
'''


def bench_floor(duration_s: float) -> None:
    """Late wake-ups of a bare 1 kHz sleep loop: the floor under every real-time figure."""
    print(_uptime())
    n = int(duration_s * 1000)
    print(f"{'loop':>28} {'late [%]':>9} {'max lateness [ms]':>18}")
    for label, prios in (("time-shared", [0]), ("SCHED_FIFO 10", [10]),
                         ("two at once, time-shared", [0, 0]), ("two at once, FIFO 10", [10, 10])):
        procs = [subprocess.Popen([sys.executable, "-c", _FLOOR, str(p), str(n)], text=True,
                                  stdout=subprocess.PIPE) for p in prios]
        outs = [p.communicate()[0].split() for p in procs]
        if any(o == ["refused"] for o in outs):
            print(f"{label:>28}  (SCHED_FIFO refused by the system)")
            continue
        for o in outs:
            print(f"{label:>28} {100 * int(o[0]) / n:>9.3f} {1e3 * float(o[1]):>18.1f}",
                  flush=True)


# --------------------------------------------------------------------------- tick CPU
def bench_tick(duration_s: float, work: Path, spy: bool) -> None:
    """CPU per tick of the paper pair's car processes vs the tight loop."""
    from agents.config import with_duration
    from agents.harness import simulate
    from formation.launch.inprocess import build_links
    from formation.rundir.directory import table_exists
    from formation.scenario.document import load_scenario

    scn = load_scenario(SCENARIOS / "paper.toml")
    cfg = with_duration(scn.to_sim_config(), 10.0)
    c0 = time.process_time()
    simulate(cfg, build_links(scn))
    tight_us = (time.process_time() - c0) / (2 * 10_000) * 1e6

    out = work / "tick"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation", "run", str(SCENARIOS / "paper.toml"), "--out",
         str(out), "--duration", str(duration_s), "--quiet"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    pids: dict[str, int] = {}
    first: dict[str, tuple[float, float]] = {}
    last: dict[str, tuple[float, float]] = {}
    spy_txt: str | None = None
    while proc.poll() is None:
        try:
            pids = json.loads((out / "log" / "processes.json").read_text())
        except (OSError, ValueError):
            time.sleep(0.1)
            continue
        running = table_exists(out / "cars" / "F1.parquet")
        for name in ("car-L", "car-F1"):
            if name in pids and running:
                cpu = _cpu_s(pids[name])
                if cpu is not None:
                    first.setdefault(name, (time.monotonic(), cpu))
                    last[name] = (time.monotonic(), cpu)
        if spy and running and spy_txt is None and _py_spy() and "car-F1" in pids:
            spy_txt = _spy(pids["car-F1"], min(10.0, duration_s / 2))
        time.sleep(0.2)
    print(f"{_uptime()}")
    print(f"tight loop (harness, one process): {tight_us:.1f} us CPU per car-tick")
    for name in ("car-L", "car-F1"):
        if name in first and name in last and last[name][0] > first[name][0] + 1.0:
            (w0, c0_), (w1, c1) = first[name], last[name]
            per_tick = (c1 - c0_) / ((w1 - w0) * 1000.0) * 1e6
            print(f"{name}: {per_tick:.1f} us CPU per 1 kHz tick in real time "
                  f"({per_tick / tight_us:.1f} x the tight loop), over {w1 - w0:.1f} s")
    try:
        m = read_metrics(out)
    except MetricsFileError as exc:
        m = None
        print(f"  ({exc})")
    if m is None or m.realtime is None:
        print("  (no metrics.json or no real-time verdict)")
    else:
        for car, v in m.realtime.cars.items():
            print(f"  {car}: late {100 * (v.late_fraction or 0):.2f} %, lag max "
                  f"{1e3 * (v.lag_max_s or 0):.2f} ms, tick period max "
                  f"{1e3 * (v.tick_period_max_s or 0):.2f} ms")
    if spy_txt:
        print("what dominates car-F1 (py-spy, share of its samples, main thread):")
        print(spy_txt)


def _py_spy() -> str | None:
    """py-spy next to this interpreter (the venv) or on PATH."""
    here = Path(sys.executable).parent / "py-spy"
    return str(here) if here.exists() else shutil.which("py-spy")


def _frame(fr: str) -> str:
    """``function (path:line)`` of a py-spy frame as ``function (file)``."""
    name, _, where = fr.partition(" (")
    return f"{name} ({Path(where.rsplit(':', 1)[0]).name})" if where else name


def _spy(pid: int, seconds: float) -> str:
    """What the control thread's busy samples are in (py-spy; it pauses the process per sample,
    so the spied run's late ticks are not a figure): the loop's own steps (frames below
    ``_ticks``; ``_ticks`` itself includes its C calls, e.g. the wake-up from ``time.sleep``) and,
    inside ``Car.tick``, its parts."""
    with tempfile.NamedTemporaryFile(suffix=".txt") as f:
        subprocess.run([str(_py_spy()), "record", "-p", str(pid), "-d", str(int(seconds)),
                        "-r", "250", "-f", "raw", "-o", f.name],
                       capture_output=True)
        lines = Path(f.name).read_text().splitlines()
    loop: dict[str, int] = {}
    tick: dict[str, int] = {}
    total = 0
    for line in lines:
        stack, _, n = line.rpartition(" ")
        frames = stack.split(";")
        i = next((i for i, fr in enumerate(frames) if fr.startswith("_ticks ")), None)
        if i is None:
            continue  # other threads (Zenoh's, the sender), start-up
        total += int(n)
        key = _frame(frames[i + 1]) if i + 1 < len(frames) else "_ticks itself (and C calls)"
        if key.startswith(("sleep", "wait")):
            key = "sleeping until the next tick (busy part)"
        loop[key] = loop.get(key, 0) + int(n)
        if key.startswith("Car.tick ("):
            sub = _frame(frames[i + 2]) if i + 2 < len(frames) else "Car.tick itself"
            tick[sub] = tick.get(sub, 0) + int(n)
    out = [f"  {100 * n / max(total, 1):5.1f} %  {k}"
           for k, n in sorted(loop.items(), key=lambda kv: -kv[1])[:8]]
    out.append("  inside Car.tick:")
    out += [f"    {100 * n / max(total, 1):5.1f} %  {k}"
            for k, n in sorted(tick.items(), key=lambda kv: -kv[1])[:8]]
    return "\n".join(out) + f"\n  ({total} busy samples of the control thread)"


# --------------------------------------------------------------------------- late ticks
LATE_OK = 0.01  # the bound: <= 1 % late ticks for every car


def late_row(n: int, rate: float, out: Path, code: int) -> tuple[str, tuple[float, ...] | None]:
    """One table line of a finished run, and its point (followers, worst %, mean %, lag ms,
    1.0 if the run broke) for the figure, or None without timing figures.

    A run whose figures are not results (no metrics, a car diverged, a car or chunks missing,
    a non-zero exit other than the real-time verdict) is flagged with what broke instead of
    printing its numbers as if they were.
    """
    try:
        m = read_metrics(out)
    except MetricsFileError:
        m = None
    if m is None or m.realtime is None or not isinstance(m.run, DistributedRun):
        return f"{n:>9} {rate:>9g}  BROKE: no metrics.json (exit {code})", None
    rt = m.realtime
    cars = rt.cars
    fr = [v.late_fraction for v in cars.values() if v.late_fraction is not None]
    lag = [v.lag_max_s for v in cars.values() if v.lag_max_s is not None]
    broke = [f"diverged {', '.join(c for c, v in m.cars.items() if v.diverged)}"
             ] if any(v.diverged for v in m.cars.values()) else []
    missing = sorted(c for c, k in m.run.missing_chunks.items() if k)
    if missing:
        broke.append(f"chunks missing from {', '.join(missing)}")
    finals = m.run.final_reports
    if len(finals) < len(m.cars):
        broke.append(f"final reports {len(finals)} of {len(m.cars)}")
    if len(fr) < len(m.cars):
        broke.append(f"timing of {len(fr)} of {len(m.cars)} cars")
    if code not in (0, 3):
        broke.append(f"exit {code}")
    sched = sorted({(r.runtime.scheduling if r.runtime else "?").split(" (")[0]
                    for r in finals.values()})
    worst = max(fr) if fr else math.nan
    verdict = "BROKE" if broke else ("holds" if worst <= LATE_OK else "late")
    line = (f"{n:>9} {rate:>9g} {100 * worst:>12.2f} {100 * sum(fr) / max(len(fr), 1):>13.2f} "
            f"{1e3 * max(lag, default=math.nan):>12.1f} {verdict:>6}  "
            f"realtime.ok {'yes' if rt.ok else 'no'}; cars {'/'.join(sched)}")
    if broke:
        line += "; " + "; ".join(broke)
    if not fr:
        return line, None
    return line, (n, 100 * worst, 100 * sum(fr) / len(fr), 1e3 * max(lag, default=math.nan),
                  float(bool(broke)))


def bench_late(chains: list[int], rates: list[float], duration_s: float, work: Path,
               repeat: int = 1) -> None:
    """Late-tick fraction vs chain length, real time (``repeat`` runs of each)."""
    from formation.launch.crowded import bus_plan
    from formation.settings import load_settings

    settings = load_settings()

    uptime = _uptime()
    print(uptime)
    results: dict[float, list[tuple[float, ...]]] = {}
    lines: list[str] = []
    print(f"{'followers':>9} {'rate [Hz]':>9} {'late max [%]':>12} {'late mean [%]':>13} "
          f"{'lag max [ms]':>12} {'result':>6}  scheduling; what broke")
    for rate in rates:
        for n in chains:
            plan = bus_plan(n + 1, rate, "real", lease_named=False, settings=settings)
            lines.append(f"  {n} followers, bus: {plan.why if plan.crowded else 'project lease'}")
            print(lines[-1])
            for r in range(repeat):
                path = chain_scenario(n, rate, work)
                out = work / f"late_{n}_{int(rate)}_{r}"
                res = _formation("run", str(path), "--out", str(out), "--duration",
                                 str(duration_s), "--quiet")
                line, point = late_row(n, rate, out, res.returncode)
                print(line, flush=True)
                lines.append(line)
                if point is not None:
                    results.setdefault(rate, []).append(point)
    (work.parent / "late.json").write_text(json.dumps(
        {"uptime": uptime, "lines": lines, "points": {str(r): p for r, p in results.items()}}))
    _plot_late(results, work.parent / "late_ticks.png")


def merge_late(dirs: list[Path], out: Path) -> None:
    """One table and one figure from the ``late.json`` of several ``--only late`` runs."""
    results: dict[float, list[tuple[float, ...]]] = {}
    for d in dirs:
        data = json.loads((d / "late.json").read_text())
        print(f"{d}: {data['uptime']}")
        for line in data["lines"]:
            print(line)
        for rate, points in data["points"].items():
            results.setdefault(float(rate), []).extend(tuple(p) for p in points)
    _plot_late(results, out / "late_ticks.png")


def _plot_late(results: dict[float, list[tuple[float, ...]]], path: Path) -> None:
    """Worst car's late ticks against followers, one line per rate (worst run of each chain);
    runs that broke (see the table) are crosses, not on the line."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for rate, points in sorted(results.items(), reverse=True):
        good = [p for p in points if not p[4]]
        worst: dict[float, float] = {}
        for p in good:
            worst[p[0]] = max(worst.get(p[0], 0.0), p[1])
        xs = sorted(worst)
        line = ax.plot(xs, [max(worst[x], 1e-3) for x in xs], "o-", label=f"{rate:g} Hz")[0]
        bad = [p for p in points if p[4]]
        if bad:
            ax.plot([p[0] for p in bad], [max(p[1], 1e-3) for p in bad], "x", ms=9,
                    color=line.get_color(), label=f"{rate:g} Hz, run broke")
    ax.axhline(100 * LATE_OK, color="grey", lw=0.8, ls="--", label="1 % bound")
    ax.set_yscale("log")
    ax.set_xlabel("followers")
    ax.set_ylabel("late ticks, worst car [%]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"figure: {path}")


# --------------------------------------------------------------------------- virtual clock
def bench_virtual(chains: list[int], duration_s: float, work: Path) -> None:
    """Virtual clock speed factor vs chain length."""
    print(_uptime())
    print(f"{'followers':>9} {'speed [x real time]':>20} {'wall [s]':>9}")
    rows = []
    for n in chains:
        path = chain_scenario(n, 1000.0, work)
        out = work / f"virtual_{n}"
        t0 = time.monotonic()
        res = _formation("run", str(path), "--out", str(out), "--duration", str(duration_s),
                         "--clock", "virtual")
        wall = time.monotonic() - t0
        speeds = _SPEED.findall(res.stdout)
        if res.returncode != 0 or not speeds:
            print(f"{n:>9}  failed (exit {res.returncode}): {res.stderr[-300:]}")
            continue
        speed = float(speeds[-1][1])
        rows.append((n, speed, speed, 0.0, True))
        print(f"{n:>9} {speed:>20.2f} {wall:>9.1f}", flush=True)
    _plot({1000.0: rows}, "followers", "speed [simulated s / wall s]",
          work.parent / "virtual_speed.png", log=False, one=True)


def _plot(results: dict[float, list[tuple[float, ...]]], xlabel: str,
          ylabel: str, path: Path, log: bool, one: bool = False) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for rate, rows in results.items():
        if rows:
            ax.plot([r[0] for r in rows], [max(r[1], 1e-3) if log else r[1] for r in rows],
                    "o-", label=None if one else f"{rate:g} Hz")
    if one:
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    else:
        ax.axhline(1.0, color="grey", lw=0.8, ls="--", label="1 % bound")
        ax.legend()
    if log:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"figure: {path}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=("floor", "tick", "late", "virtual"), default=None)
    ap.add_argument("--duration", type=float, default=10.0, help="run length, s (default 10)")
    ap.add_argument("--chains", default="1,5,10,20", help="followers per chain")
    ap.add_argument("--rates", default="1000,250", help="control rates for --only late, Hz")
    ap.add_argument("--out", default=None, help="directory for runs and figures")
    ap.add_argument("--spy", action="store_true", help="py-spy the follower (tick)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per chain and rate (late)")
    ap.add_argument("--merge", default=None,
                    help="late: only merge the late.json of these --out directories (commas)")
    args = ap.parse_args(argv)
    chains = [int(c) for c in args.chains.split(",")]
    rates = [float(r) for r in args.rates.split(",")]
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-runtime-"))
    work = base / "runs"
    work.mkdir(parents=True, exist_ok=True)
    if args.merge:
        merge_late([Path(d) for d in args.merge.split(",")], base)
        return 0
    if args.only in (None, "floor"):
        print("===== the machine's floor: a bare 1 kHz sleep loop")
        bench_floor(args.duration)
    if args.only in (None, "tick"):
        print("===== CPU per tick in a real-time car process")
        bench_tick(args.duration, work, args.spy)
    if args.only in (None, "late"):
        print("===== late ticks vs chain length (real time)")
        bench_late(chains, rates, args.duration, work, args.repeat)
    if args.only in (None, "virtual"):
        print("===== virtual clock speed vs chain length")
        bench_virtual(chains, args.duration, work)
    print(f"runs in {work}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
