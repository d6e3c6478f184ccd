"""``meta.json``: what a run directory holds, for any tool that opens it.

Written when a run's tables are final (the one-process run, the recorder's finalisation,
``formation convert``), from the one declaration of every table (``formation/rundir/tables.py``)
and the files on disk: every kind of table with its meaning and its columns (name, dtype, unit,
meaning), every file of that kind with its row count, the formation version that wrote the run
and the schema version of its ``metrics.json``. `RunMeta` is the model;
``docs/meta.schema.json`` is its JSON Schema, and the column reference of
``docs/run-directory.md`` is generated here too (``python -m formation.rundir.meta --schema
docs/meta.schema.json --update docs/run-directory.md``; a test fails when either is stale).

A column a file has but its kind does not declare (another law's own columns) is listed with its
stored dtype and the unit and meaning of its Arrow field metadata (a built-in law's, or a user
law's that declares a ``schema``), else no unit and the meaning `UNDECLARED` (a run of an older
version); a declared column a file lacks
(a car whose telemetry stayed empty gets no error columns) is named in that file's ``lacks``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Final, Literal

import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import BaseModel, ConfigDict, Field

from formation.rundir.directory import TABLE_FORMAT, RunDirectory, read_json, write_json
from formation.rundir.tables import TABLE_KINDS, TableKind
from formation.scenario.reference import spliced
from formation.version import VERSION

META_VERSION: Final = 1
"""The version of ``meta.json``'s layout."""
UNDECLARED: Final = "not declared by this version of formation"

_Strict = ConfigDict(extra="forbid", frozen=True)
Dtype = Literal["float64", "int64"]


class ColumnMeta(BaseModel):
    """One column of a kind of table."""

    model_config = _Strict
    name: str = Field(description="the column's name in the files")
    dtype: Dtype = Field(description="its stored type")
    unit: str = Field(description="SI unit; `1` dimensionless; empty for a code, flag, index "
                      "or count")
    meaning: str = Field(description="what the value is, one line")


class FileMeta(BaseModel):
    """One table file."""

    model_config = _Strict
    path: str = Field(description="relative to the run directory, `/`-separated")
    rows: int = Field(ge=0, description="rows in the file")
    lacks: list[str] = Field(default_factory=list,
                             description="columns of its kind this file does not have")


class TableMeta(BaseModel):
    """One kind of table: where its files are, what a row is, its columns, its files."""

    model_config = _Strict
    directory: str = Field(description="the subdirectory of the run directory")
    file: str = Field(description="the file-name pattern inside it")
    meaning: str = Field(description="what a row is, one line")
    columns: list[ColumnMeta] = Field(description="in file order")
    files: list[FileMeta] = Field(description="every file of this kind in the run, sorted")


class RunMeta(BaseModel):
    """The whole of ``meta.json``."""

    model_config = ConfigDict(extra="forbid", frozen=True, title="meta.json")
    meta_version: int = Field(META_VERSION, description="the version of this file's layout",
                              json_schema_extra={"const": META_VERSION})
    formation_version: str = Field(description="the formation that wrote the tables")
    metrics_schema_version: int | None = Field(
        description="`schema_version` of the run's metrics.json (docs/metrics.schema.json); "
        "null without one")
    table_format: str = Field(description="how the tables are stored")
    tables: list[TableMeta] = Field(description="every kind of table, in layout order")


def _dtype(t: pa.DataType | str) -> Dtype:
    """The dtype of `meta.json` of an Arrow type or a declared dtype."""
    if t == "float64" or (isinstance(t, pa.DataType) and pa.types.is_floating(t)):
        return "float64"
    if t == "int64" or (isinstance(t, pa.DataType) and pa.types.is_integer(t)):
        return "int64"
    raise ValueError(f"a run table column of type {t} (expected float64 or int64)")


def _table(run: RunDirectory, kind: TableKind) -> TableMeta:
    declared = {c.name: c for c in kind.columns}
    columns = [ColumnMeta(name=c.name, dtype=_dtype(c.dtype), unit=c.unit, meaning=c.meaning)
               for c in kind.columns]
    files: list[FileMeta] = []
    paths = sorted(p for p in run.table_paths() if p.parent.name == kind.directory)
    for path in paths:
        rel = path.relative_to(run.path).as_posix()
        if not path.is_file():
            raise ValueError(f"{rel}: still in part files; merge them first "
                             f"(RunDirectory.consolidate)")
        schema = pq.read_schema(path)
        for name in schema.names:
            stored = _dtype(schema.field(name).type)
            if name in declared and declared[name].dtype != stored:
                raise ValueError(f"{rel}: column {name!r} is stored as {stored}, declared "
                                 f"{declared[name].dtype}: run `formation convert "
                                 f"{run.path}`")
            if name not in declared and all(c.name != name for c in columns):
                raw = schema.field(name).metadata or {}
                md = {k.decode(): v.decode() for k, v in raw.items()}
                columns.append(ColumnMeta(name=name, dtype=stored, unit=md.get("unit", ""),
                                          meaning=md.get("meaning") or UNDECLARED))
        lacks = [c.name for c in columns if c.name not in schema.names]
        files.append(FileMeta(path=rel, rows=pq.read_metadata(path).num_rows, lacks=lacks))
    return TableMeta(directory=kind.directory, file=kind.file, meaning=kind.meaning,
                     columns=columns, files=files)


def build_meta(run: RunDirectory) -> RunMeta:
    """The ``meta.json`` of `run` as it is on disk (ValueError if a table is not final)."""
    version = None
    if run.metrics_path.is_file():
        raw = read_json(run.metrics_path)
        v = raw.get("schema_version") if isinstance(raw, dict) else None
        version = v if isinstance(v, int) and not isinstance(v, bool) else None
    return RunMeta(formation_version=VERSION, metrics_schema_version=version,
                   table_format=TABLE_FORMAT, tables=[_table(run, k) for k in TABLE_KINDS])


def write_meta(run: RunDirectory) -> RunMeta:
    """Write ``meta.json`` of `run` (atomically) and return it."""
    meta = build_meta(run)
    write_json(run.meta_path, meta.model_dump(mode="json"))
    return meta


def read_meta(run: RunDirectory) -> RunMeta | None:
    """``meta.json`` of `run` as its model; None if the run has none (older runs)."""
    if not run.meta_path.is_file():
        return None
    return RunMeta.model_validate_json(run.meta_path.read_text(encoding="utf-8"))


def meta_schema() -> dict[str, Any]:
    """The JSON Schema of ``meta.json``."""
    return RunMeta.model_json_schema()


def meta_schema_text() -> str:
    """:func:`meta_schema` as the text of ``docs/meta.schema.json``."""
    return json.dumps(meta_schema(), indent=2) + "\n"


DOC_BEGIN: Final = ("<!-- BEGIN table columns: generated by `python -m formation.rundir.meta "
                    "--update docs/run-directory.md` -->")
DOC_END: Final = "<!-- END table columns -->"


def columns_markdown() -> str:
    """Every kind of table and its columns as markdown (``docs/run-directory.md``'s part
    between `DOC_BEGIN` and `DOC_END`)."""
    out: list[str] = []
    for kind in TABLE_KINDS:
        out += [f"### `{kind.directory}/{kind.file}`", "", kind.meaning[0].upper()
                + kind.meaning[1:] + ".", "", "| column | dtype | unit | meaning |",
                "|---|---|---|---|"]
        out += [f"| `{c.name}` | {c.dtype} | {c.unit or '-'} | {c.meaning.replace('|', '&#124;')} |"
                for c in kind.columns]
        out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    """``python -m formation.rundir.meta [--schema FILE] [--update DOC]``: write the JSON Schema
    of ``meta.json``, or the column reference into a document; neither: print the reference."""
    ap = argparse.ArgumentParser(prog="python -m formation.rundir.meta",
                                 description="meta.json's JSON Schema, and the column reference "
                                             "of docs/run-directory.md.")
    ap.add_argument("--schema", metavar="FILE", default=None,
                    help="write the JSON Schema of meta.json to FILE")
    ap.add_argument("--update", metavar="DOC", default=None,
                    help="rewrite the generated column reference of DOC (between its markers)")
    args = ap.parse_args(argv)
    if args.schema is not None:
        Path(args.schema).write_text(meta_schema_text(), encoding="utf-8")
    if args.update is not None:
        doc = Path(args.update)
        doc.write_text(spliced(doc.read_text(encoding="utf-8"), columns_markdown(), DOC_BEGIN,
                               DOC_END), encoding="utf-8")
    if args.schema is None and args.update is None:
        sys.stdout.write(columns_markdown())
    return 0


__all__ = [
    "DOC_BEGIN", "DOC_END", "META_VERSION", "UNDECLARED", "ColumnMeta", "FileMeta", "RunMeta",
    "TableMeta", "build_meta", "columns_markdown", "meta_schema", "meta_schema_text",
    "read_meta", "write_meta",
]

if __name__ == "__main__":
    raise SystemExit(main())
