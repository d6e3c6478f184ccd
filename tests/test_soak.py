"""``formation soak``: a short real soak of the paper pair writes sane samples of every process,
plots them, stays within the disk it stated, and refuses when that disk is not free."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import pytest

from formation.launch.soak import SAMPLE_COLUMNS, disk_needed, read_samples
from formation.scenario.document import load_scenario
from tests.helpers.e2e import PYTHON, ROOT, SCENARIOS

PAPER = SCENARIOS / "paper.toml"


@pytest.mark.integration
@pytest.mark.slow
def test_a_short_soak_samples_every_process(tmp_path: Path) -> None:
    out = tmp_path / "soak"
    seconds, every = 12.0, 3.0
    proc = subprocess.run([str(PYTHON), "-m", "formation", "soak", str(PAPER), "--minutes",
                           repr(seconds / 60), "--every", str(every), "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    first_line = proc.stdout.splitlines()[0]
    need = disk_needed(load_scenario(PAPER), seconds)
    assert f"{need / 1e9:.2f} GB" in first_line  # said before the run started
    header = (out / "soak" / "samples.csv").read_text().splitlines()[0]
    assert tuple(header.split(",")) == SAMPLE_COLUMNS
    data = read_samples(out / "soak" / "samples.csv")
    assert set(data) == {"launcher", "recorder", "car-L", "car-F1"}
    for name, rows in data.items():
        alive = [r for r in rows if r.pid > 0]
        assert len(alive) >= 3, (name, rows)  # 12 s of run at 3 s, start-up and end aside
        ts = [r.t_s for r in (rows[:-1] if name.startswith("car-") else rows)]  # the final row
        assert ts == sorted(ts)
        assert all(b - a >= every - 0.5 for a, b in zip(ts, ts[1:], strict=False)), ts
        for r in alive:
            assert 10.0 < r.rss_mb < 2000.0 and r.fds >= 3 and r.threads >= 1, r
    f1 = [r for r in data["car-F1"] if r.latency_samples > 0]
    assert f1, data["car-F1"]
    for r in f1:  # the link into F1 is ideal: latency is the bus's, well under a period of T
        assert 0 < r.latency_p50_s <= r.latency_p99_s <= r.latency_p9999_s <= r.latency_max_s
        assert r.latency_max_s < 0.5, r
    last = {name: rows[-1] for name, rows in data.items()}
    for car in ("car-L", "car-F1"):
        # the final row (metrics.json): every tick of the run, 1 kHz plus its pre-roll; the
        # samples before it, from the part files, count up to about that
        assert last[car].ticks >= 1000 * seconds, last[car]
        during = data[car][-2]
        assert 0.8 * last[car].ticks <= during.ticks <= last[car].ticks, (during, last[car])
        assert 0 <= last[car].late_ticks <= last[car].ticks
        assert last[car].missing_chunks == 0, last[car]
    assert last["car-F1"].lost_samples == 0 and math.isnan(last["car-L"].lost_samples)
    sizes = [r.run_dir_bytes for r in data["launcher"]]
    assert max(sizes) <= need
    # the final rows (taken after the launcher exited) hold the finished directory's size; the
    # launcher's last periodic sample may come before the run's end wrote its figures
    assert last["car-L"].run_dir_bytes == pytest.approx(rd_size(out), rel=0.01)
    assert (out / "soak" / "soak.png").stat().st_size > 10_000
    assert "missing chunks {}" in proc.stdout


def rd_size(out: Path) -> int:
    return sum(f.stat().st_size for f in out.rglob("*") if f.is_file()
               and "soak" not in f.relative_to(out).parts)


def test_a_soak_refuses_without_the_disk_it_needs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from formation.cli.app import main
    from formation.launch import soak

    need = disk_needed(load_scenario(PAPER), 600.0)
    monkeypatch.setattr(soak.shutil, "disk_usage",
                        lambda p: shutil._ntuple_diskusage(10 * need, 9 * need, need - 1))
    out = tmp_path / "never"
    assert main(["soak", str(PAPER), "--minutes", "10", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "refused" in err and "GB free" in err, err
    assert not out.exists()  # nothing started


def test_a_soak_longer_than_memory_allows_is_refused(capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    from formation.cli.app import main

    assert main(["soak", str(PAPER), "--minutes", str(365 * 24 * 60)]) == 2
    assert "--minutes" in capsys.readouterr().err


def test_disk_needed_bounds_a_measured_run_directory() -> None:
    # the bound grows with the run and covers at least the raw bytes of the tables
    scn = load_scenario(PAPER)
    a, b = disk_needed(scn, 600.0), disk_needed(scn, 1200.0)
    raw_per_s = 8 * 1000 * 2 * (25 + 2)  # two cars' telemetry alone at 1 kHz, float64
    assert b - a >= raw_per_s * 600.0
