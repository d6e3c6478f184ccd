"""recording.mcap (read back with the independent `mcap` reader) and the live Foxglove view
(seen by a `websockets` client)."""

from __future__ import annotations

import asyncio
import json
import math
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from formation.launch.inprocess import run_inprocess
from formation.rundir.directory import read_table
from formation.rundir.recording import RECORD_RATE_HZ, SCENE_RATE_HZ
from formation.scenario.document import packaged_scenario

JL = packaged_scenario("jitter_loss")
ROOT = Path(__file__).resolve().parents[1]


# -- a minimal protobuf wire reader (the recording's PoseInFrame, field numbers of the
#    published foxglove schemas), so the test does not trust the SDK that wrote the file
def _fields(buf: bytes) -> dict[int, list]:
    out: dict[int, list] = {}
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            val, i = _varint(buf, i)
        elif wire == 1:
            val, i = struct.unpack_from("<d", buf, i)[0], i + 8
        elif wire == 2:
            n, i = _varint(buf, i)
            val, i = buf[i : i + n], i + n
        elif wire == 5:
            val, i = struct.unpack_from("<f", buf, i)[0], i + 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(num, []).append(val)
    return out


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = val = 0
    while True:
        b = buf[i]
        i += 1
        val |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return val, i


def _pose_xy_yaw(data: bytes) -> tuple[float, float, float]:
    """PoseInFrame {3: pose {1: position {1: x, 2: y}, 2: orientation {3: z, 4: w}}}."""
    pose = _fields(_fields(data)[3][0])
    pos = _fields(pose[1][0])
    q = _fields(pose[2][0]) if 2 in pose else {}
    z, w = q.get(3, [0.0])[0], q.get(4, [0.0])[0]
    return pos.get(1, [0.0])[0], pos.get(2, [0.0])[0], 2 * math.atan2(z, w)


def _read(path: Path) -> tuple[dict[str, str], dict[str, list[tuple[int, bytes]]]]:
    schemas: dict[str, str] = {}
    msgs: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            schemas[channel.topic] = schema.name if schema else ""
            msgs.setdefault(channel.topic, []).append((message.log_time, message.data))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta["scenario"]["resolved_json"])["scenario"]["name"] == "jitter_loss"
    return schemas, msgs


def test_inprocess_recording_read_back(tmp_path: Path) -> None:
    duration = 3.0
    out = run_inprocess(JL, tmp_path / "r", duration_s=duration, plots=False)
    schemas, msgs = _read(out / "recording.mcap")
    for car in ("L", "F1"):
        assert schemas[f"/cars/{car}/pose"] == "foxglove.PoseInFrame"
        assert schemas[f"/cars/{car}/pose_measured"] == "foxglove.PoseInFrame"
        assert schemas[f"/cars/{car}/errors"] == "formation.TrackingError"
        assert schemas[f"/cars/{car}/inputs"] == "formation.Inputs"
        n = round(duration * RECORD_RATE_HZ)  # one per 20 ms of the run clock
        for topic in ("pose", "pose_measured", "errors", "inputs"):
            assert len(msgs[f"/cars/{car}/{topic}"]) == n, (car, topic)
        # every message's log time is the run clock of a telemetry row, and its content that
        # row's true pose, error and inputs
        tel = read_table(out / "cars" / f"{car}.parquet")
        t_ns = np.round(tel["t_s"] * 1e9).astype(np.int64)
        for (lt, data), (lt_e, err) in zip(msgs[f"/cars/{car}/pose"][::17],
                                           msgs[f"/cars/{car}/errors"][::17], strict=True):
            assert lt == lt_e
            (k,) = np.flatnonzero(t_ns == lt)
            x, y, yaw = _pose_xy_yaw(data)
            assert (x, y) == (tel["x_m"][k], tel["y_m"][k])
            assert math.isclose(math.remainder(yaw - tel["theta_rad"][k], 2 * math.pi), 0.0,
                                abs_tol=1e-9)
            e = json.loads(err)
            assert e["e_m"] == pytest.approx(math.hypot(tel["x_m"][k] - tel["ref_x_m"][k],
                                                        tel["y_m"][k] - tel["ref_y_m"][k]))
        log_times = [lt for lt, _ in msgs[f"/cars/{car}/pose"]]
        assert log_times == sorted(log_times) and log_times[0] == 0
    assert schemas["/scene"] == "foxglove.SceneUpdate"
    assert len(msgs["/scene"]) == 2 * round(duration * SCENE_RATE_HZ)
    assert schemas["/reference"] == "foxglove.SceneUpdate"
    # one event per dropped sample, as in the link's ground truth
    link = read_table(out / "links" / "L__F1.parquet")
    drops = int(np.sum((link["dropped"] > 0) & (link["t_source_s"] >= 0)))
    assert drops > 0
    assert schemas["/links/L__F1/events"] == "foxglove.Log"
    assert len(msgs["/links/L__F1/events"]) == drops


async def _watch_live(live_json: Path, topics: list[str], deadline: float,
                      need: dict[str, int] | None = None) -> dict[str, int]:
    """Messages received per topic, until each has ``need[topic]`` (default 3) or the deadline."""
    need = {t: (need or {}).get(t, 3) for t in topics}
    import websockets

    while not live_json.exists():
        if time.monotonic() > deadline:
            raise AssertionError("the recorder never wrote log/live.json")
        await asyncio.sleep(0.05)
    port = json.loads(live_json.read_text())["port"]
    got: dict[str, int] = {}
    # foxglove-sdk 0.30 speaks "foxglove.sdk.v1"; older servers "foxglove.websocket.v1"
    async with websockets.connect(f"ws://127.0.0.1:{port}",
                                  subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
        ids: dict[int, str] = {}
        sub_of: dict[int, str] = {}
        while time.monotonic() < deadline and not all(got.get(t, 0) >= need[t] for t in topics):
            msg = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            if isinstance(msg, str):
                j = json.loads(msg)
                if j.get("op") == "advertise":
                    new = [c for c in j["channels"] if c["topic"] in topics]
                    ids.update({c["id"]: c["topic"] for c in new})
                    subs = [{"id": 100 + c["id"], "channelId": c["id"]} for c in new]
                    sub_of.update({100 + c["id"]: c["topic"] for c in new})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif msg[0] == 1:  # message data: opcode, u32 subscription id, u64 log time, payload
                topic = sub_of[struct.unpack_from("<I", msg, 1)[0]]
                got[topic] = got.get(topic, 0) + 1
        assert set(ids.values()) == set(topics), f"advertised {sorted(ids.values())}"
    return got


@pytest.mark.integration
def test_live_view_and_distributed_recording(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formation.cli.app", "run", str(JL), "--duration", "4",
           "--live", "0", "--quiet", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        topics = ["/cars/L/pose", "/cars/F1/pose", "/cars/F1/errors", "/scene", "/reference"]
        # the reference path was logged once, before this client came: it gets it on subscribing
        need = {"/reference": 1}
        got = asyncio.run(_watch_live(out / "log" / "live.json", topics,
                                      time.monotonic() + 90.0, need))
        assert all(got.get(t, 0) >= need.get(t, 3) for t in topics), got
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=30)
    assert rc == 0, proc.stdout.read().decode() if proc.stdout else ""
    schemas, msgs = _read(out / "recording.mcap")
    tel = read_table(out / "cars" / "F1.parquet")
    t = tel["t_s"][tel["t_s"] >= 0]
    # the recorder wrote one pose per 20 ms of what it received
    expected = len(np.unique(np.floor(t * RECORD_RATE_HZ + 1e-6)))
    assert len(msgs["/cars/F1/pose"]) == expected and expected >= 0.9 * 4 * RECORD_RATE_HZ
    assert schemas["/cars/L/pose_measured"] == "foxglove.PoseInFrame"


@pytest.mark.slow
def test_recording_grows_linearly_and_holds_the_reference_once(tmp_path: Path) -> None:
    # Three lengths of the same run: equal increments of run time must add equal bytes (a
    # reference path sent again every second, as long as the run, made the file quadratic).
    paper = packaged_scenario("paper")
    sizes, refs = {}, {}
    for duration in (10.0, 20.0, 30.0):
        out = run_inprocess(paper, tmp_path / f"r{duration:g}", duration_s=duration,
                            plots=False)
        path = out / "recording.mcap"
        sizes[duration] = path.stat().st_size
        with open(path, "rb") as fh:
            per_topic: dict[str, list[tuple[int, int]]] = {}
            for _, channel, message in make_reader(fh).iter_messages():
                per_topic.setdefault(channel.topic, []).append(
                    (message.log_time, len(message.data)))
        refs[duration] = per_topic.pop("/reference")
        # every other message is small and of a size independent of the run's length
        assert max(n for msgs in per_topic.values() for _, n in msgs) < 1024
    for duration, ref in refs.items():
        assert len(ref) == 1 and ref[0][0] == 0, (duration, ref)  # once, at the start
    first, second = sizes[20.0] - sizes[10.0], sizes[30.0] - sizes[20.0]
    print(f"\nrecording.mcap: {sizes}; +10 s adds {first} then {second} bytes")
    assert abs(second - first) <= 0.15 * first, sizes


def test_reference_entity_persists() -> None:
    # SceneUpdate {2: entities {3: id, 4: lifetime Duration {1: sec, 2: nsec}, 11: lines}}:
    # lifetime 0 (absent or all-zero) keeps the entity until it is replaced
    from agents.references import make_reference
    from formation.rundir.recording import REFERENCE_MAX_POINTS, reference_update

    sim = load_scenario_sim()
    ref = make_reference(sim.reference)
    for duration, points in ((10.0, 201), (1e6, REFERENCE_MAX_POINTS)):
        update = reference_update(ref, duration)
        (entity,) = _fields(update.encode())[2]
        e = _fields(entity)
        assert e[3] == [b"reference"]
        lifetime = _fields(e[4][0]) if 4 in e else {}
        assert all(v == 0 for vals in lifetime.values() for v in vals)
        (line,) = [_fields(b) for b in e[11]]
        assert len(line[5]) == points, duration  # LinePrimitive {5: points}: bounded


def load_scenario_sim():
    from formation.scenario.document import load_scenario

    return load_scenario(packaged_scenario("paper")).to_sim_config()
