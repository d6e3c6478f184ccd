"""Put encodings (application/msgpack;formation.<Message>) and `formation echo`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from bus import encodings as enc
from bus.keys import RunKeys
from bus.messages import Control, PoseSample, encode
from bus.session import EmbeddedRouter, open_session
from bus.subscription import PosePublisher
from formation.process.echo import decode_sample
from formation.process.telemetry import encode_chunk

ROOT = Path(__file__).resolve().parents[1]


def _pose(seq: int) -> PoseSample:
    return PoseSample(car_id="F1", seq=seq, t_source_s=0.01 * seq, x_m=1.5, y_m=-2.0)


def test_decode_by_encoding_then_by_key() -> None:
    pose = encode(_pose(7))
    schema, value = decode_sample("formation/r/car/F1/pose", "application/msgpack;"
                                  "formation.PoseSample", pose)
    assert schema == enc.POSE and value["seq"] == 7 and value["x_m"] == 1.5
    # no encoding (an older publisher): the key's last segment decides
    assert decode_sample("formation/r/car/F1/pose", "", pose)[1]["car_id"] == "F1"
    ctl = encode(Control(kind="stop", run_id="r"))
    assert decode_sample("formation/r/control", str(enc.encoding(enc.CONTROL)), ctl)[1][
        "kind"] == "stop"
    import numpy as np

    chunk = encode_chunk("F1", "cars", 3, ["t_s", "x_m"], np.zeros((4, 2)))
    s, v = decode_sample("formation/r/car/F1/telemetry", str(enc.encoding(enc.TABLE_CHUNK)),
                         chunk)
    assert (s, v) == (enc.TABLE_CHUNK, {"car": "F1", "table": "cars", "seq": 3, "rows": 4,
                                        "columns": ["t_s", "x_m"]})
    # hostile or foreign payloads: said, never raised
    assert decode_sample("x/pose", str(enc.encoding(enc.POSE)), b"\xc1")[1]["rejected"]
    assert decode_sample("x/y", "", b"hello") == ("text", "hello")
    assert decode_sample("x/y", "", b"\xc1\xff")[0] == "bytes"
    with pytest.raises(ValueError, match="unknown schema"):
        enc.encoding("formation.Nope")


@pytest.mark.integration
@pytest.mark.parametrize("how", ["connect", "run id"])
def test_echo_prints_live_samples_with_their_encoding(how: str, tmp_path: Path) -> None:
    keys = RunKeys("echo-test")
    with EmbeddedRouter() as router:
        endpoint = router.endpoint
        cmd = [sys.executable, "-m", "formation", "echo", "--run", "echo-test", "car/*/pose",
               "--json", "--count", "3", "--timeout", "30"]
        if how == "connect":
            cmd += ["--connect", endpoint]
        else:  # a run id alone: its directory is found under ./runs (the launcher's bus.json)
            log = tmp_path / "runs" / "paper-20260101-000000" / "log"
            log.mkdir(parents=True)
            (log / "bus.json").write_text(json.dumps({"run_id": "echo-test",
                                                      "connect": [endpoint]}))
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, start_new_session=True,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        seen: list[str] = []
        try:
            with open_session(router.peer_settings()) as s:
                # any Zenoh subscriber sees what the payload is
                plain = s.declare_subscriber(keys.poses_all(), lambda smp: seen.append(
                    str(smp.encoding)))
                with PosePublisher(s, keys.pose("F1")) as pub:
                    deadline = time.monotonic() + 60
                    seq = 0
                    while proc.poll() is None and time.monotonic() < deadline:
                        pub.put(_pose(seq))
                        seq += 1
                        time.sleep(0.02)
                plain.undeclare()
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err.decode()
    lines = [json.loads(x) for x in out.decode().splitlines()]
    assert len(lines) == 3
    for line in lines:
        assert line["key"] == keys.pose("F1")
        assert line["encoding"] == "application/msgpack;formation.PoseSample"
        assert line["schema"] == enc.POSE and line["value"]["car_id"] == "F1"
    seqs = [x["value"]["seq"] for x in lines]
    assert seqs == sorted(seqs)
    assert seen and set(seen) == {"application/msgpack;formation.PoseSample"}


def test_echo_bad_input_exits_2(tmp_path: Path) -> None:
    from formation.cli.app import main

    (tmp_path / "notarun").mkdir()
    assert main(["echo", "--run", str(tmp_path / "notarun"), "car/*/pose"]) == 2
    assert main(["echo", "--connect", "nonsense", "formation/**"]) == 2


def test_echo_says_what_to_pass_for_an_unknown_run_id_and_a_gone_router(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from formation.cli.app import main

    monkeypatch.chdir(tmp_path)
    assert main(["echo", "--run", "20260101-000000-deadbeef", "car/*/pose"]) == 2
    assert "pass the run directory" in capsys.readouterr().err  # not a silent wait
    log = tmp_path / "runs" / "ended" / "log"
    log.mkdir(parents=True)
    (log / "bus.json").write_text(json.dumps({"run_id": "ended",
                                              "connect": ["tcp/127.0.0.1:9"]}))
    t0 = time.monotonic()
    assert main(["echo", "--run", "ended", "car/*/pose"]) == 1
    assert "no router answers at tcp/127.0.0.1:9" in capsys.readouterr().err
    assert time.monotonic() - t0 < 20
    assert zenoh  # the module is importable where the tests run
