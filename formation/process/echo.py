"""``formation echo [--run ID|RUN_DIR] [--connect EP] [--json] [--count N] KEYEXPR``: live bus
traffic, decoded, one line per sample (as ``ros2 topic echo`` does).

The decoder is chosen by the sample's Zenoh encoding (``bus/encodings.py``:
``application/msgpack;formation.<Message>``), else by the key's last segment (``pose``,
``status``, ``telemetry``, ``control``); anything else is shown as generic msgpack, UTF-8 text or
hex. A telemetry chunk is summarised (car, table, seq, rows, columns), not dumped.

``--run`` takes a run id (the key prefix ``formation/<run>/``; KEYEXPR is then relative to it)
or a run directory written by ``formation run``, whose ``log/bus.json`` gives the run id and the
endpoint of the run's embedded router; a run id alone is looked up under ``./runs/`` (or needs
``--connect``). Without ``--run`` KEYEXPR is absolute (``formation/**``). A router that does not
answer within ``CONNECT_TIMEOUT_MS`` is an error, and where it listens is said on stderr.
Lines: ``KEY SCHEMA {fields}``; with ``--json`` one JSON object per line with ``key``,
``encoding``, ``schema`` and ``value``. Ends on Ctrl-C (exit 0) or after ``--count`` samples.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from bus import encodings as enc
from bus.config import split_endpoints
from bus.keys import RunKeys
from bus.messages import Control, PoseSample, decode
from formation.process.telemetry import decode_chunk, decode_report

BUS_FILE = "bus.json"  # in <run>/log/: {"run_id", "connect"} (written by the launcher)
RUNS_DIR = "runs"  # where `formation run` puts run directories by default (relative to the cwd)
CONNECT_TIMEOUT_MS = 3000  # echo gives up on a router that does not answer this soon, ms
_BY_LEAF = {"pose": enc.POSE, "status": enc.CAR_REPORT, "telemetry": enc.TABLE_CHUNK,
            "control": enc.CONTROL, "horizon": enc.HORIZON}


def plain_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, bytes):
        return f"<{len(v)} bytes>"
    if isinstance(v, dict):
        return {str(k): plain_value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [plain_value(x) for x in v]
    return v


def decode_sample(key: str, encoding: str, payload: bytes) -> tuple[str, Any]:
    """(schema, value) of one sample; never raises (an undecodable payload says why)."""
    schema = enc.schema_of(encoding) or _BY_LEAF.get(key.rsplit("/", 1)[-1])
    # status/telemetry: formation.process.telemetry
    models: dict[str, type[PoseSample] | type[Control]] = {enc.POSE: PoseSample,
                                                          enc.CONTROL: Control}
    try:
        if schema in models:
            msg = decode(payload, models[schema])
            if isinstance(msg, models[schema]):
                return schema, msg.model_dump()
            return schema, {"rejected": str(getattr(msg, "reason", msg))}
        if schema == enc.CAR_REPORT:

            r = decode_report(payload)
            return schema, r.model_dump() if not isinstance(r, str) else {"rejected": r}
        if schema == enc.TABLE_CHUNK:

            c = decode_chunk(payload)
            if isinstance(c, str):
                return schema, {"rejected": c}
            return schema, {"car": c.car, "table": c.table, "seq": c.seq, "rows": c.n,
                            "columns": list(c.cols)}
        return schema or "msgpack", msgpack.unpackb(payload, raw=False)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
        pass
    try:
        return "text", payload.decode("utf-8")
    except UnicodeDecodeError:
        return "bytes", payload[:64].hex() + ("..." if len(payload) > 64 else "")


def resolve_target(args: argparse.Namespace) -> tuple[str, list[str] | None]:
    """(the absolute key expression, endpoints to connect to or None)."""
    key = args.keyexpr
    connect: list[str] | None = None
    if args.connect:
        connect = [e for c in args.connect for e in split_endpoints(c, "--connect")]
    if args.run:
        run_id = args.run
        bus_file = Path(args.run) / "log" / BUS_FILE
        if not Path(args.run).is_dir() and connect is None:  # a run id: find its directory
            found = find_run(args.run, Path(RUNS_DIR))
            if found is None:
                raise ValueError(
                    f"--run {args.run}: no run directory under ./{RUNS_DIR} has that run id, and "
                    f"no --connect was given: pass the run directory (--run {RUNS_DIR}/<name>) "
                    f"or the endpoint of its router (--connect tcp/HOST:PORT)")
            bus_file = found / "log" / BUS_FILE
        if bus_file.is_file():
            info = json.loads(bus_file.read_text(encoding="utf-8"))
            run_id = info["run_id"]
            connect = connect or list(info.get("connect") or []) or None
        elif Path(args.run).is_dir():
            raise ValueError(f"{args.run}: a directory without log/{BUS_FILE} (not a run "
                             f"started by this version's `formation run`)")
        root = RunKeys(run_id).root
        key = key if key.startswith("formation/") else f"{root}/{key.lstrip('/')}"
    zenoh.KeyExpr(key)  # ValueError on a bad expression
    return key, connect




def find_run(run_id: str, runs: Path) -> Path | None:
    """The run directory under `runs` whose ``log/bus.json`` names `run_id` (newest first)."""
    for bus in sorted(runs.glob(f"*/log/{BUS_FILE}"), reverse=True):
        try:
            if json.loads(bus.read_text(encoding="utf-8")).get("run_id") == run_id:
                return bus.parent.parent
        except (OSError, ValueError):
            continue
    return None


def recv_within(sub: Any, timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is not None:
            return s
        time.sleep(0.005)
    return None
