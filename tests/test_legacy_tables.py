"""Run directories of the old compact codec still open, and `formation convert` rewrites them.

The fixtures in tests/data/ were written by formation itself before tables became plain
Parquet (tests/data/README.md): a 0.3 s paper run in the codec form, the same tables as the
plain float64 copies `formation export --parquet` wrote then (the expected values), and a table
of hostile columns (NaN payloads, -0.0, infinities, subnormals, duplicates) with its plain copy.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import formation
from formation.cli.app import main
from formation.rundir import directory as rd
from formation.rundir import legacy
from formation.rundir.meta import read_meta
from formation.rundir.tables import table_kind

DATA = Path(__file__).resolve().parent / "data"
RUN = DATA / "legacy-codec-run"
EXPECTED = DATA / "legacy-codec-run.expected"


def _bits(a: object) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64).tobytes()


def _expected() -> dict[str, pa.Table]:
    return {f"{p.parent.name}/{p.name}": pq.read_table(p) for p in EXPECTED.rglob("*.parquet")}


def test_the_fixtures_are_in_the_old_form() -> None:
    """What the other tests rely on: the codec is there, under mangled names."""
    raw = pq.read_table(RUN / "cars" / "F1.parquet")
    info = legacy.codec_info(raw)
    assert info is not None and info["same_as"] and info["delta"]
    assert "x_m" not in raw.column_names and "x_m.bits_d3" in raw.column_names
    assert raw.schema.field("x_m.bits_d3").type == pa.int64()


def test_an_old_run_directory_opens_with_every_value_exact() -> None:
    expected = _expected()
    assert len(expected) == 3
    with formation.open_run(RUN) as run:
        for key, table in expected.items():
            got = run.tables[key.removesuffix(".parquet")]
            assert got.column_names == table.column_names, key
            for c in table.column_names:
                assert _bits(got[c].to_numpy()) == _bits(table[c].to_numpy()), (key, c)
        assert run.metrics is not None and run.metrics.cars["F1"].role == "follower"
    tel = rd.RunDirectory.open(RUN).read_telemetry()  # the project's numpy reader too
    assert _bits(tel["F1"]["x_m"]) == _bits(expected["cars/F1.parquet"]["x_m"].to_numpy())


def test_hostile_columns_decode_bit_for_bit() -> None:
    got = rd.read_arrow(DATA / "legacy-codec-hostile.parquet")
    want = pq.read_table(DATA / "legacy-codec-hostile.expected.parquet")
    assert got.column_names == want.column_names
    for c in want.column_names:
        assert _bits(got[c].to_numpy()) == _bits(want[c].to_numpy()), c
    payload = np.asarray(got["payload_nan"].to_numpy()).view(np.int64)
    assert payload[0] == 0x7FF8_0000_0000_0ABC  # a NaN's payload survives


def test_broken_or_newer_codec_metadata_is_a_clear_error(tmp_path: Path) -> None:
    raw = pq.read_table(DATA / "legacy-codec-hostile.parquet")
    broken = raw.drop_columns(["noise"])
    with pytest.raises(ValueError, match="lacks column 'noise'"):
        legacy.decode(broken)
    newer = raw.replace_schema_metadata({legacy.CODEC_KEY: b'{"version": 99}'})
    pq.write_table(newer, tmp_path / "n.parquet")
    with pytest.raises(ValueError, match="unknown table codec"):
        rd.read_arrow(tmp_path / "n.parquet")


def test_convert_rewrites_plain_tables_with_declared_dtypes(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture
                                                            ) -> None:
    run = tmp_path / "old"
    shutil.copytree(RUN, run)
    assert main(["convert", str(run)]) == 0
    assert "3 table(s) rewritten" in capsys.readouterr().out
    for key, want in _expected().items():
        path = run / key
        raw = pq.read_table(path)  # no project reader: what any tool sees
        assert legacy.codec_info(raw) is None and raw.column_names == want.column_names, key
        kind = table_kind(path.parent.name)
        for c in want.column_names:
            declared = kind.column(c)
            assert declared is not None, (key, c)
            assert np.dtype(raw.schema.field(c).type.to_pandas_dtype()).name == declared.dtype
            assert _bits(raw[c].to_numpy()) == _bits(want[c].to_numpy()), (key, c)
    meta = read_meta(rd.RunDirectory.open(run))
    assert meta is not None and meta.metrics_schema_version == 2
    assert sorted(f.path for t in meta.tables for f in t.files) == sorted(_expected())
    mtimes = {p: p.stat().st_mtime_ns for p in run.rglob("*.parquet")}
    assert main(["convert", str(run)]) == 0  # a second time: nothing to do
    assert "0 table(s) rewritten" in capsys.readouterr().out
    assert mtimes == {p: p.stat().st_mtime_ns for p in run.rglob("*.parquet")}


def test_convert_keeps_a_table_it_cannot_convert_exactly(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    run = tmp_path / "old"
    shutil.copytree(RUN, run)
    link = run / "links" / "L__F1.parquet"
    table = rd.read_arrow(link)
    seq = np.array(table["seq"].to_numpy(), dtype=float)
    seq[3] = 2.5  # an integer column that is no integer: int64 cannot hold it
    bad = table.set_column(table.column_names.index("seq"), "seq", pa.array(seq))
    pq.write_table(bad, link)
    before = link.read_bytes()
    assert main(["convert", str(run)]) == 2
    err = capsys.readouterr().err
    assert "L__F1.parquet" in err and "'seq'" in err and "row 3" in err
    assert link.read_bytes() == before  # kept as it was
    assert not list(run.rglob("*.converting"))


def test_old_export_and_setting_name_their_replacement(capsys: pytest.CaptureFixture) -> None:
    assert main(["export", str(RUN), "--parquet"]) == 2
    assert "formation convert" in capsys.readouterr().err
