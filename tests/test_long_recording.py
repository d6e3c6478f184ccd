"""A real distributed recording, watched while it runs: recording.mcap grows linearly with the
run's length, the recorder's part files stay bounded in number and its memory stays flat once
it has merged its first part files (the first merges load Arrow's compute and Parquet code and
set up their buffers, once)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest

from formation.rundir import directory as rd
from tests.helpers.e2e import SCENARIOS, launch, pid_gone, read_pids, stop_all

pytestmark = [pytest.mark.integration, pytest.mark.slow]

PAPER = SCENARIOS / "paper.toml"


def _status_kb(pid: int, field: str) -> float:
    """A ``/proc/<pid>/status`` field in kB (VmRSS, VmHWM), NaN when the process is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return math.nan


def _watch(out: Path, duration_s: float) -> dict[str, float]:
    """Run the paper pair for ``duration_s`` s in real time; while it runs, the most part
    files any table had at once, and the recorder's resident memory early in the recording
    (4 s after its second merge of FAN_IN part files), late in it (3 s before the run's end) and
    at its peak (the final merge and the metrics and figures after it)."""
    run = launch(PAPER, out, "--duration", str(duration_s), "--quiet")
    most_parts, rss_early, rss_late, hwm = 0, math.nan, math.nan, math.nan
    t_early = t_late = math.nan
    try:
        while run.proc.poll() is None:
            pids = read_pids(out) or {}
            rec = pids.get("recorder")
            for d in out.glob(f"*/*{rd.PARTS_SUFFIX}"):
                most_parts = max(most_parts, len(list(d.glob("*.parquet"))))
            if rec is not None and not pid_gone(rec):
                cars = out / "cars" / f"L{rd.PARTS_SUFFIX}"
                if math.isnan(t_early) and cars.is_dir():  # the first flush: t ~ 1 s
                    first_flush = time.monotonic()
                    t_early = first_flush + 2 * rd.FAN_IN + 4.0  # past two merges (1 s flushes)
                    t_late = first_flush + duration_s - 4.0  # before the run ends
                now = time.monotonic()
                if not math.isnan(t_early) and math.isnan(rss_early) and now > t_early:
                    rss_early = _status_kb(rec, "VmRSS")
                if not math.isnan(rss_early) and now < t_late:
                    rss_late = _status_kb(rec, "VmRSS")
                h = _status_kb(rec, "VmHWM")  # monotone: its last reading is the peak so far
                hwm = h if not math.isnan(h) else hwm
            time.sleep(0.05)
        rc = run.proc.wait(timeout=5)
    finally:
        if run.proc.poll() is None:
            stop_all(run)
    assert rc == 0, run.stderr()[-3000:]
    return {"mcap": float((out / rd.RECORDING_FILE).stat().st_size), "parts": most_parts,
            "rss_early_kb": rss_early, "rss_late_kb": rss_late, "hwm_kb": hwm}


def test_a_real_recording_grows_linearly_with_bounded_parts_and_memory(tmp_path: Path) -> None:
    short, long_ = 10.0, 60.0
    a = _watch(tmp_path / "short", short)
    b = _watch(tmp_path / "long", long_)
    rate_first = a["mcap"] / short
    rate_added = (b["mcap"] - a["mcap"]) / (long_ - short)
    print(f"\nrecording.mcap {a['mcap']:.0f} B in {short:g} s, {b['mcap']:.0f} B in {long_:g} s:"
          f" {rate_first:.0f} B/s, then {rate_added:.0f} B/s; most part files of a table "
          f"{a['parts']}, {b['parts']}; recorder {b['rss_early_kb'] / 1024:.1f} MB early, "
          f"{b['rss_late_kb'] / 1024:.1f} MB late, peak at the end {b['hwm_kb'] / 1024:.1f} MB")
    # a file quadratic in the run's length (c t^2) adds (long + short) / short = 7 times as many
    # bytes per second after the first 10 s; a linear one about as many (the paper's phases,
    # blend and steady state, write somewhat different numbers of events)
    assert abs(rate_added - rate_first) <= 0.25 * rate_first, (a, b)
    # 60 s of 1 s flushes, unmerged, are 60 part files of each table; merged, at most FAN_IN
    # of level 0 and the merged ones of level 1 (while a merge ends, its output and inputs)
    assert b["parts"] <= rd.FAN_IN + math.ceil(long_ / rd.FAN_IN), b
    # while recording, the recorder holds a flush interval of rows and one row group of a merge
    assert not math.isnan(b["rss_early_kb"]) and not math.isnan(b["rss_late_kb"]), b
    assert b["rss_late_kb"] - b["rss_early_kb"] < 10 * 1024, b
    assert b["hwm_kb"] >= b["rss_late_kb"], b
