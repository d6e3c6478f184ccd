"""The compact lossless table storage (formation/rundir/table_codec.py) through the run
directory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from formation.rundir import directory as rd
from formation.rundir import table_codec as codec

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64).tobytes()


def _hostile(n: int) -> dict[str, np.ndarray]:
    """Columns that break naive float deltas: specials, sign changes, bit-pattern extremes."""
    rng = np.random.default_rng(7)
    t = np.arange(n) * 1e-3
    smooth = 4.0 * np.sin(0.5 * t + 0.3)  # crosses zero: sign-bit jumps of the bit patterns
    special = smooth.copy()
    special[::7] = np.nan
    special[3::11] = -0.0  # bit pattern 0x8000000000000000 = int64 minimum
    special[5::13] = np.inf
    special[6::17] = -np.inf
    special[8::19] = 5e-324  # smallest subnormal
    special[9::23] = -np.finfo(np.float64).max
    payload = np.full(n, np.nan)
    payload.view(np.int64)[::3] = 0x7FF8_0000_0000_0ABC  # a NaN with a payload
    return {
        "t_s": t, "smooth": smooth, "special": special, "noise": rng.standard_normal(n),
        "copy_of_smooth": smooth.copy(), "flag": (rng.random(n) < 0.1).astype(float),
        "const": np.full(n, 2.5), "payload_nan": payload, "copy_of_t": t.copy(),
    }


def _telemetry(n: int) -> dict[str, np.ndarray]:
    """Smooth telemetry columns (one table of a car), n rows."""
    t = np.arange(n) * 1e-3
    return {c: np.sin(t + i) for i, c in enumerate(rd.TELEMETRY_COLUMNS)}


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4, 5000])
def test_round_trip_is_bit_exact_for_hostile_columns(tmp_path: Path, n: int) -> None:
    cols = _hostile(n)
    path = tmp_path / "x.parquet"
    rd.write_table(path, cols)
    back = rd.read_table(path)
    assert list(back) == list(cols)
    for c, a in cols.items():
        assert _bits(back[c]) == _bits(a), c


def test_duplicates_are_stored_once_and_smooth_columns_as_differences(tmp_path: Path) -> None:
    cols = _hostile(5000)
    path = tmp_path / "x.parquet"
    rd.write_table(path, cols)
    raw = pq.read_table(path)
    info = codec.codec_info(raw)
    assert info is not None and info["columns"] == list(cols)
    assert info["same_as"] == {"copy_of_smooth": "smooth", "copy_of_t": "t_s"}
    assert "copy_of_smooth" not in raw.column_names
    assert info["delta"].get("smooth", 0) >= 2  # a sine sampled at 1 kHz is smooth
    assert "noise" not in info["delta"]  # white noise: differencing only adds bits
    # a tool reading the file directly must not find integers under the signal's own name
    k = info["delta"]["smooth"]
    assert "smooth" not in raw.column_names and codec.stored_name("smooth", k) in raw.column_names
    assert raw.schema.field(codec.stored_name("smooth", k)).type == "int64"
    # the point of it: a smooth column costs far less than plain BYTE_STREAM_SPLIT float64
    one = {"smooth": cols["smooth"]}
    rd.write_table(tmp_path / "c.parquet", one)
    rd.write_plain_parquet(tmp_path / "p.parquet", rd.to_arrow(one))
    compact = (tmp_path / "c.parquet").stat().st_size
    plain = (tmp_path / "p.parquet").stat().st_size
    assert compact < 0.6 * plain, (compact, plain)


def test_plain_option_and_parquet_export_are_readable_without_the_codec(tmp_path: Path) -> None:
    from formation.cli.app import main

    cols = _hostile(300)
    run = rd.RunDirectory(tmp_path / "r")
    rd.write_table(run.path / "cars" / "a.parquet", cols)
    assert main(["export", str(run.path), "--parquet", "--out", str(tmp_path / "o")]) == 0
    plain = pq.read_table(tmp_path / "o" / "cars" / "a.parquet")  # no project reader
    assert codec.codec_info(plain) is None and plain.column_names == list(cols)
    for c, a in cols.items():
        assert _bits(plain[c].to_numpy()) == _bits(a), c
    assert main(["export", str(run.path), "--parquet", "--csv"]) == 2
    plain_run = rd.RunDirectory(tmp_path / "plain", plain=True)  # FORMATION_PLAIN_TABLES
    plain_run.write_link("a", "b", {c: np.zeros(3) for c in rd.LINK_COLUMNS})
    with plain_run.car_writer("a") as w:  # what a recorder writes: parts, then the merge
        w.append_columns(_telemetry(50))
    for path in (plain_run.link_path("a", "b"), plain_run.car_path("a")):
        assert codec.codec_info(pq.read_table(path)) is None, path
    assert codec.codec_info(pq.read_table(run.path / "cars" / "a.parquet")) is not None


def test_plain_tables_setting_reaches_the_tables_of_a_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from formation.cli.app import main

    monkeypatch.setenv("FORMATION_PLAIN_TABLES", "yes")
    out = tmp_path / "run"
    assert main(["run", "--inprocess", str(PAPER), "--duration", "0.3", "--out", str(out),
                 "--quiet"]) == 0
    for path in rd.RunDirectory.open(out).table_paths():
        assert codec.codec_info(pq.read_table(path)) is None, path
    monkeypatch.setenv("FORMATION_PLAIN_TABLES", "sometimes")
    assert main(["run", "--inprocess", str(PAPER), "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()  # nothing started


def test_codec_metadata_mismatch_is_an_error(tmp_path: Path) -> None:
    table, _, _ = codec.encode(rd.to_arrow({"a": np.linspace(0, 1, 50)}))
    (stored,) = table.column_names
    broken = table.drop_columns([stored]).append_column("b", table[stored])
    with pytest.raises(ValueError, match="lacks column 'a'"):
        codec.decode(broken)
    newer = table.replace_schema_metadata({codec.CODEC_KEY: b'{"version": 99}'})
    with pytest.raises(ValueError, match="unknown table codec"):
        codec.decode(newer)


def test_harness_run_reads_back_as_the_cars_computed_it(tmp_path: Path) -> None:
    """A real (short) paper run: every stored column equals the harness's own arrays."""
    import dataclasses

    from agents.harness import simulate
    from formation.analysis.metrics import error_series
    from formation.launch.inprocess import build_links, write_result
    from formation.scenario.document import load_scenario, packaged_scenario

    scn = load_scenario(packaged_scenario("paper"))
    cfg = scn.to_sim_config()
    cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, duration_s=3.0))
    result = simulate(cfg, build_links(scn))
    run = rd.RunDirectory(tmp_path / "run")
    write_result(run, result)
    tel, links = run.read_telemetry(), run.read_links()
    series = error_series(result.telemetry, cfg.cars)
    for cid, table in result.telemetry.items():
        assert set(rd.TELEMETRY_COLUMNS) <= set(tel[cid])
        for c in rd.TELEMETRY_COLUMNS:
            assert _bits(tel[cid][c]) == _bits(table[c]), (cid, c)
        assert _bits(tel[cid]["err_local_m"]) == _bits(series[cid].error_m), cid
    for key, table in result.links.items():
        for c in table:
            assert _bits(links[key][c]) == _bits(table[c]), (key, c)
    # and it is stored compactly: x_meas_m (no sensor noise in paper.toml) is not stored twice
    info = codec.codec_info(pq.read_table(run.car_path("F1")))
    assert info is not None and info["same_as"].get("x_meas_m") == "x_m"
