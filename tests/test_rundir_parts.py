"""A recorded table's part files (formation/rundir/directory.py): bounded in number by merging
FAN_IN at a time, in chunk order through every merge, crash safe, and merged at the end in
bounded memory."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formation.rundir import directory as rd

ROOT = Path(__file__).resolve().parents[1]


def _on_disk(path: Path) -> list[str]:
    return sorted(f.name for f in rd.parts_dir(path).glob("*.parquet"))


def test_part_files_stay_bounded_and_readable(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    w = rd.TableWriter(path, ("t_s", "v"), flush_every=1)
    n = rd.FAN_IN ** 2 + 3 * rd.FAN_IN + 5  # two levels of merges and some of each below
    most = 0
    for i in range(n):
        w.append_row([i * 1e-3, float(i)])
        files = _on_disk(path)
        assert len(files) == w.part_files
        most = max(most, len(files))
        if i % 37 == 0 or i == n - 1:  # a recording still running reads every row so far
            back = rd.read_table(path)
            np.testing.assert_array_equal(back["v"], np.arange(i + 1, dtype=float))
    levels = math.ceil(math.log(n, rd.FAN_IN))
    print(f"\n{n} flushes: at most {most} part files, {len(_on_disk(path))} at the end")
    assert most <= (rd.FAN_IN - 1) * levels + 1  # +1: the moment before a merge
    assert len(_on_disk(path)) == 3 + 5 + 1  # 1 of level 2, 3 of level 1, 5 single flushes
    w.close()
    np.testing.assert_array_equal(rd.read_table(path)["v"], np.arange(n, dtype=float))


@pytest.mark.parametrize("stream", [False, True])
def test_chunks_out_of_order_are_in_order_through_every_merge(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stream: bool) -> None:
    # Chunks of 1-3 rows; some arrive far too late (a resend after many merges); small row
    # groups so that a chunk's rows span two of them in a merged part.
    monkeypatch.setattr(rd, "ROW_GROUP_ROWS", 5)
    if stream:  # the merged table streamed as well
        monkeypatch.setattr(rd, "IN_MEMORY_MAX_ROWS", 10)
    rng = np.random.default_rng(3)
    n_chunks = 400
    sizes = rng.integers(1, 4, n_chunks)
    order = list(range(n_chunks))
    for late, at in ((5, 300), (17, 120), (250, 399), (0, 60)):  # chunk `late` after `at`
        order.remove(late)
        order.insert(order.index(at) + 1, late)
    path = tmp_path / "c.parquet"
    w = rd.TableWriter(path, ("chunk", "row"), flush_every=1, chunk_ordered=True)
    for k in order:
        w.append_rows(np.column_stack([np.full(sizes[k], k), np.arange(sizes[k])]), k)
    expected_chunk = np.repeat(np.arange(n_chunks), sizes).astype(float)
    expected_row = np.concatenate([np.arange(s) for s in sizes]).astype(float)
    running = rd.read_table(path)
    np.testing.assert_array_equal(running["chunk"], expected_chunk)
    np.testing.assert_array_equal(running["row"], expected_row)
    w.close()
    merged = rd.read_arrow(path)
    assert rd.ORDER_COLUMN not in merged.column_names
    np.testing.assert_array_equal(merged["chunk"].to_numpy(), expected_chunk)
    np.testing.assert_array_equal(merged["row"].to_numpy(), expected_row)


def test_a_crash_between_a_merge_and_the_removal_doubles_nothing(tmp_path: Path) -> None:
    path = tmp_path / "x.parquet"
    w = rd.TableWriter(path, ("v",), flush_every=1)
    for i in range(rd.FAN_IN - 1):
        w.append_row([float(i)])
    saved = tmp_path / "saved"
    shutil.copytree(rd.parts_dir(path), saved)
    w.append_row([float(rd.FAN_IN - 1)])  # the merge
    assert len(_on_disk(path)) == 1
    for f in saved.glob("*.parquet"):  # as if the sources had not been removed yet
        shutil.copy(f, rd.parts_dir(path))
    np.testing.assert_array_equal(rd.read_table(path)["v"], np.arange(rd.FAN_IN, dtype=float))
    assert rd.consolidate(path)
    np.testing.assert_array_equal(rd.read_table(path)["v"], np.arange(rd.FAN_IN, dtype=float))


_MERGE = """
import sys, numpy as np
from formation.rundir.directory import TableWriter

def hwm_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024

w = TableWriter(sys.argv[1], tuple(f"c{i}" for i in range(25)), flush_every=1000,
                chunk_ordered=True)
rng = np.random.default_rng(0)
for k in range(int(sys.argv[2]) // 1000):
    w.append_rows(np.cumsum(rng.standard_normal((1000, 25)), axis=0), k)
before = hwm_mb()
w.close()
print(before, hwm_mb())
"""


def test_a_long_table_is_merged_in_bounded_memory(tmp_path: Path) -> None:
    # 600 000 rows of 25 float64 columns are 120 MB: merging them as one table needs that
    # several times; streamed, one row group plus the rows out of order.
    n = 600_000
    out = subprocess.run([sys.executable, "-c", _MERGE, str(tmp_path / "big.parquet"), str(n)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600, check=True)
    before, after = map(float, out.stdout.split())
    print(f"\npeak resident memory writing {before:.0f} MB, after the merge {after:.0f} MB")
    assert after - before < 40.0
    back = rd.read_arrow(tmp_path / "big.parquet")
    assert back.num_rows == n and back.column_names == [f"c{i}" for i in range(25)]
