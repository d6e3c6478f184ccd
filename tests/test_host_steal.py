"""The hypervisor's steal over a car's loop (formation/process/host_steal.py) and where it is
reported (``metrics.json["realtime"]``, the real-time warning)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from formation.analysis.realtime import check_realtime, realtime_metrics
from formation.process.host_steal import STAT_PATH, StealMeter, read_steal_s

TCK = os.sysconf("SC_CLK_TCK")


def _stat(path: Path, steal_ticks: int, n_fields: int = 10) -> None:
    # user nice system idle iowait irq softirq steal guest guest_nice; per-CPU lines follow
    fields = [111, 0, 222, 333, 4, 0, 5, steal_ticks, 0, 0][:n_fields]
    path.write_text("cpu  " + " ".join(map(str, fields)) + "\ncpu0 9 9 9 9 9 9 9 9999 0 0\n"
                    "intr 1 2 3\n")


def test_steal_is_the_eighth_field_of_the_total_cpu_line(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    _stat(stat, 250)
    assert read_steal_s(stat) == 250 / TCK  # not cpu0's 9999, not another column
    _stat(stat, 250, n_fields=7)  # an old kernel without the steal field
    assert read_steal_s(stat) is None
    assert read_steal_s(tmp_path / "absent") is None


def test_the_meter_gives_the_share_of_the_machine_taken(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    _stat(stat, 1000)
    meter = StealMeter(path=stat, n_cpus=2)
    with meter:
        time.sleep(0.2)
        _stat(stat, 1000 + TCK // 10)  # 0.1 s of steal during the interval
    assert meter.steal_s == pytest.approx(0.1)
    # 0.1 s out of >= 0.2 s x 2 CPUs: at most a quarter of the machine, and more than nothing
    assert 0.0 < meter.steal_fraction <= 0.25  # type: ignore[operator]
    assert set(meter.as_dict()) == {"host_steal_s", "host_steal_fraction"}
    blind = StealMeter(path=tmp_path / "absent")
    with blind:
        pass
    assert blind.steal_fraction is None and blind.as_dict() == {}


@pytest.mark.skipif(read_steal_s() is None, reason=f"{STAT_PATH} has no steal field here")
def test_the_real_proc_stat_is_read() -> None:
    s0 = read_steal_s()
    assert s0 is not None and s0 >= 0.0
    assert read_steal_s() >= s0  # type: ignore[operator]  # a counter since boot


def _timing(lateness: np.ndarray) -> dict[str, np.ndarray]:
    n = lateness.size
    return {"tick": np.arange(n, dtype=float), "t_s": np.arange(n) / 1e3,
            "lateness_s": lateness, "skipped": np.zeros(n)}


def test_the_verdict_reports_the_largest_steal_and_the_warning_says_it() -> None:
    timing = {"L": _timing(np.zeros(100)), "F1": _timing(np.full(100, 0.2))}
    runtime = {"L": {"scheduling": "x", "host_steal_s": 0.3, "host_steal_fraction": 0.004},
               "F1": {"scheduling": "x", "host_steal_s": 0.9, "host_steal_fraction": 0.012}}
    rt = realtime_metrics(timing, {"L": 1e3, "F1": 1e3}, runtime)
    assert rt.host_steal_fraction_max == 0.012
    said: list[str] = []
    check_realtime(rt, False, said.append)
    assert "F1" in said[0] and "1.20 %" in said[0] and "steal" in said[0]
    bare = realtime_metrics(timing, {"L": 1e3, "F1": 1e3})  # no car could measure it
    assert bare.host_steal_fraction_max is None
    quiet: list[str] = []
    check_realtime(bare, False, quiet.append)
    assert "steal" not in quiet[0]
