"""``formation echo [--run ID|RUN_DIR] [--connect EP] [--json] [--count N] KEYEXPR``: live bus
traffic, decoded, one line per sample (as ``ros2 topic echo`` does).

The decoder is chosen by the sample's Zenoh encoding (``bus/encodings.py``:
``application/msgpack;formation.<Message>``), else by the key's last segment (``pose``,
``status``, ``telemetry``, ``control``); anything else is shown as generic msgpack, UTF-8 text or
hex. A telemetry chunk is summarised (car, table, seq, rows, columns), not dumped.

``--run`` takes a run id (the key prefix ``formation/<run>/``; KEYEXPR is then relative to it)
or a run directory written by ``formation run``, whose ``log/bus.json`` gives the run id and the
endpoint of the run's embedded router. Without ``--run`` KEYEXPR is absolute (``formation/**``).
Lines: ``KEY SCHEMA {fields}``; with ``--json`` one JSON object per line with ``key``,
``encoding``, ``schema`` and ``value``. Ends on Ctrl-C (exit 0) or after ``--count`` samples.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from bus import encodings as enc
from bus.config import BusSettings, split_endpoints
from bus.keys import RunKeys
from bus.messages import Control, PoseSample, Status, Telemetry, decode
from bus.session import open_session, undeclare_quietly

BUS_FILE = "bus.json"  # in <run>/log/: {"run_id", "connect"} (written by the launcher)
_BY_LEAF = {"pose": enc.POSE, "status": enc.CAR_REPORT, "telemetry": enc.TABLE_CHUNK,
            "control": enc.CONTROL, "horizon": enc.HORIZON}


def _plain(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, bytes):
        return f"<{len(v)} bytes>"
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def decode_sample(key: str, encoding: str, payload: bytes) -> tuple[str, Any]:
    """(schema, value) of one sample; never raises (an undecodable payload says why)."""
    schema = enc.schema_of(encoding) or _BY_LEAF.get(key.rsplit("/", 1)[-1])
    models = {enc.POSE: PoseSample, enc.CONTROL: Control, enc.STATUS: Status,
              enc.TELEMETRY: Telemetry}
    try:
        if schema in models:
            msg = decode(payload, models[schema])
            if isinstance(msg, models[schema]):
                return schema, msg.model_dump()
            return schema, {"rejected": str(getattr(msg, "reason", msg))}
        if schema == enc.CAR_REPORT:
            from formation.telemetry import decode_report

            r = decode_report(payload)
            return schema, r.model_dump() if not isinstance(r, str) else {"rejected": r}
        if schema == enc.TABLE_CHUNK:
            from formation.telemetry import decode_chunk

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


def _resolve(args: argparse.Namespace) -> tuple[str, list[str] | None]:
    """(the absolute key expression, endpoints to connect to or None)."""
    key = args.keyexpr
    connect: list[str] | None = None
    if args.connect:
        connect = [e for c in args.connect for e in split_endpoints(c, "--connect")]
    if args.run:
        run_id = args.run
        bus_file = Path(args.run) / "log" / BUS_FILE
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


def cli_echo(args: argparse.Namespace) -> int:
    """``formation echo``: exit 0 on Ctrl-C or after ``--count`` samples, 2 on bad input."""
    try:
        key, connect = _resolve(args)
        settings = BusSettings.from_env()
        if connect:
            settings = settings.with_connect(connect).model_copy(update={"mode": "client"})
            settings = BusSettings.model_validate(settings.model_dump())
    except (ValueError, KeyError, OSError, zenoh.ZError) as exc:
        print(f"formation echo: {exc}", file=sys.stderr)
        return 2
    n = 0
    limit = args.count
    out = sys.stdout
    with open_session(settings) as session:
        sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(4096))
        try:
            while limit is None or n < limit:
                sample = sub.recv() if limit is None else _recv(sub, args.timeout)
                if sample is None:
                    break
                k = str(sample.key_expr)
                e = str(sample.encoding)
                schema, value = decode_sample(k, e, sample.payload.to_bytes())
                if args.json:
                    out.write(json.dumps({"key": k, "encoding": e, "schema": schema,
                                          "value": _plain(value)}) + "\n")
                else:
                    out.write(f"{k} {schema} {json.dumps(_plain(value))}\n")
                out.flush()
                n += 1
        except KeyboardInterrupt:
            pass
        finally:
            undeclare_quietly(sub)
    return 0


def _recv(sub: Any, timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is not None:
            return s
        time.sleep(0.005)
    return None
