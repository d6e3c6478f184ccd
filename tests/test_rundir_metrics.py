"""Run directory (crash-safe Parquet, CSV export, atomic JSON, layout); metrics, synthetic."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from formation.analysis import metrics as fm
from formation.rundir import directory as rd

DT = 1e-3
W = 0.5  # rad/s
R = 4.0  # m


def circle(t: np.ndarray) -> np.ndarray:
    return np.column_stack([R * np.cos(W * t), R * np.sin(W * t)])


def line_path(t: np.ndarray, p0=(1.0, -2.0), th=0.7, v=0.4) -> np.ndarray:
    return np.column_stack([p0[0] + v * math.cos(th) * t, p0[1] + v * math.sin(th) * t])


def telemetry(t: np.ndarray, p: np.ndarray, ref: np.ndarray | None = None, **extra) -> dict:
    n = t.size
    tab = {c: np.zeros(n) for c in rd.TELEMETRY_COLUMNS}
    tab["t_s"] = t
    tab["x_m"], tab["y_m"] = p[:, 0], p[:, 1]
    if ref is not None:
        tab["ref_x_m"], tab["ref_y_m"] = ref[:, 0], ref[:, 1]
    tab.update(extra)
    return tab


def circle_car(t: np.ndarray, p: np.ndarray, **extra) -> dict:
    """Telemetry of a car on the circle: heading, speed, inputs consistent with the path."""
    th = np.arctan2(p[:, 1], p[:, 0]) + np.pi / 2
    return telemetry(
        t, p, theta_rad=th, v_mps=np.full(t.size, R * W), w_radps=np.full(t.size, W), **extra
    )


# ------------------------------------------------------------------------------ rundir
def test_layout_and_open(tmp_path: Path) -> None:
    run = rd.RunDirectory(tmp_path / "r")
    for sub in ("cars", "links", "timing", "figures", "log"):
        assert (tmp_path / "r" / sub).is_dir()
    with pytest.raises(ValueError, match="cars/ holds no telemetry"):
        rd.RunDirectory.open(tmp_path / "r")
    with pytest.raises(ValueError, match="no such directory"):
        rd.RunDirectory.open(tmp_path / "nope")
    run.write_telemetry("leader", telemetry(np.arange(3) * DT, np.zeros((3, 2))))
    assert rd.RunDirectory.open(tmp_path / "r").car_ids() == ["leader"]
    with pytest.raises(ValueError, match="invalid car id"):
        run.link_path("a__b", "c")
    with pytest.raises(ValueError, match="invalid car id"):
        run.car_path("../x")


def test_scenario_copy_and_resolved(tmp_path: Path) -> None:
    src = tmp_path / "s.toml"
    src.write_text("[scenario]\nname = 'x'\n")
    run = rd.RunDirectory(tmp_path / "r")
    run.write_scenario(src)
    assert run.scenario_path.read_text() == src.read_text()
    run.write_resolved({"a": 1})
    assert run.read_resolved() == {"a": 1}
    with pytest.raises(ValueError):
        run.write_scenario()


def test_default_run_path_is_unique(tmp_path: Path) -> None:
    now = datetime(2024, 5, 6, 7, 8, 9)
    p1 = rd.default_run_path("paper", tmp_path, now)
    assert p1 == tmp_path / "paper-20240506-070809"
    p1.mkdir()
    p2 = rd.default_run_path("paper", tmp_path, now)
    assert p2 == tmp_path / "paper-20240506-070809-2"
    p2.mkdir()
    assert rd.default_run_path("paper", tmp_path, now).name.endswith("-3")
    assert rd.default_run_path("a b/c", tmp_path, now).name == "a_b_c-20240506-070809"


def test_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    n = 2500
    tab = {c: rng.normal(size=n) * 10.0 ** rng.integers(-6, 3) for c in rd.TELEMETRY_COLUMNS}
    tab["t_s"] = 1.7e9 + np.arange(n) * DT  # run clock far from its epoch
    tab["mode"] = rng.integers(0, 3, size=n).astype(float)
    tab["x_m"][5] = np.nan
    path = tmp_path / "t.parquet"
    with rd.TableWriter(path, rd.TELEMETRY_COLUMNS, flush_every=300) as w:
        for i in range(0, n, 700):
            w.append_columns({k: v[i : i + 700] for k, v in tab.items()})
    assert not rd.parts_dir(path).exists()  # merged on close
    back = rd.read_table(path)
    assert list(back) == list(rd.TELEMETRY_COLUMNS)
    for c in rd.TELEMETRY_COLUMNS:  # float64 end to end: bit for bit (NaN where it was)
        np.testing.assert_array_equal(back[c], tab[c])


def test_rows_mapping_nan_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "l.parquet"
    w = rd.TableWriter(path, rd.LINK_COLUMNS, flush_every=2)
    w.append_row([0, 0.0, 0.0, 0.0, 0.001, 0, 0])
    w.append_row(dict(seq=1, t_source_s=0.01, t_arrival_s=0.01, injected_delay_s=0.0,
                      t_receive_s=float("nan"), dropped=1, duplicate=0))
    with pytest.raises(ValueError, match="values"):
        w.append_row([1, 2])
    with pytest.raises(ValueError, match="lacks"):
        w.append_row({"seq": 1})
    w.close()
    w.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        w.append_row([0] * 7)
    back = rd.read_table(path)
    assert back["seq"].tolist() == [0.0, 1.0]
    assert math.isnan(back["t_receive_s"][1]) and back["dropped"][1] == 1.0


def test_flush_every_bounds_what_is_on_disk(tmp_path: Path) -> None:
    path = tmp_path / "x.parquet"
    w = rd.TableWriter(path, ("t_s", "v"), flush_every=10)
    for i in range(25):
        w.append_row([i * DT, i])
    # 2 complete parts of 10 rows readable while writing, the last 5 still in memory
    assert len(list(rd.parts_dir(path).glob("*.parquet"))) == 2
    assert rd.read_table(path)["v"].tolist() == list(map(float, range(20)))
    w.close()
    assert rd.read_table(path)["v"].tolist() == list(map(float, range(25)))


def test_flush_after_s_writes_rows_that_wait_too_long(tmp_path: Path) -> None:
    path = tmp_path / "x.parquet"
    w = rd.TableWriter(path, ("t_s", "v"), flush_every=10**6, flush_after_s=0.05)
    w.append_row([0.0, 1.0])
    w.flush_if_due()
    with pytest.raises(ValueError, match="no rows written yet"):
        rd.read_table(path)  # nothing flushed before the deadline
    time.sleep(0.06)
    w.flush_if_due()
    assert rd.read_table(path)["v"].tolist() == [1.0]
    w.close()


def test_empty_table_and_leftover_parts(tmp_path: Path) -> None:
    path = tmp_path / "e.parquet"
    rd.TableWriter(path, ("t_s", "v")).close()
    assert rd.read_table(path)["v"].shape == (0,)
    with pytest.raises(FileNotFoundError):
        rd.read_table(tmp_path / "none.parquet")
    (tmp_path / "bad.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(ValueError, match="not a readable Parquet"):
        rd.read_table(tmp_path / "bad.parquet")
    # an interrupted merge: the merged file wins, the parts are removed by consolidate
    w = rd.TableWriter(tmp_path / "m.parquet", ("t_s", "v"), flush_every=1)
    w.append_row([0.0, 7.0])
    rd.write_table(tmp_path / "other.parquet", {"t_s": np.zeros(1), "v": np.ones(1)})
    os.replace(tmp_path / "other.parquet", tmp_path / "m.parquet")
    assert rd.read_table(tmp_path / "m.parquet")["v"].tolist() == [1.0]
    assert rd.consolidate(tmp_path / "m.parquet")
    assert not rd.parts_dir(tmp_path / "m.parquet").exists()


_WRITER = """
import sys, numpy as np
from formation.rundir.directory import TableWriter
w = TableWriter(sys.argv[1], ("t_s", "a", "b"), flush_every=7)
i = 0
while True:
    w.append_row([i * 1e-3, float(i), 1.0 / (i + 1)])
    i += 1
"""


def test_killed_writer_leaves_a_readable_table(tmp_path: Path) -> None:
    run = rd.RunDirectory(tmp_path / "run")
    path = run.car_path("k")
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path)],
        cwd=Path(__file__).resolve().parents[1],
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            d = rd.parts_dir(path)  # more than 100 flushes, merged FAN_IN at a time
            names = [f.name.removesuffix(".parquet") for f in d.glob("*.parquet")]
            if max((int(n.split("-")[-1]) for n in names), default=0) > 100:
                break
            if proc.poll() is not None:
                pytest.fail(f"writer exited early with {proc.returncode}")
            time.sleep(0.01)
        else:
            pytest.fail("writer produced no data within 60 s")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert run.car_ids() == ["k"]  # a table still in parts is a table
    back = rd.read_table(path)
    n = len(back["a"])
    assert n >= 700 and n % 7 == 0
    np.testing.assert_array_equal(back["a"], np.arange(n, dtype=float))
    np.testing.assert_array_equal(back["b"], 1.0 / (np.arange(n) + 1))
    assert run.consolidate() == 1
    assert not rd.parts_dir(path).exists() and path.is_file()
    np.testing.assert_array_equal(rd.read_table(path)["a"], np.arange(n, dtype=float))


def test_export_csv(tmp_path: Path) -> None:
    from formation.cli.app import main
    from formation.rundir.export import export_csv

    run = rd.RunDirectory(tmp_path / "r")
    x = np.array([4.0, 4.0 + 1.3e-13, np.nan])
    run.write_telemetry("L", telemetry(1.7e9 + np.arange(3) * DT, np.column_stack([x, x])))
    files = export_csv(run.path)
    assert [f.relative_to(run.path).as_posix() for f in files] == ["csv/cars/L.csv"]
    lines = files[0].read_text().splitlines()
    assert lines[0].split(",") == list(rd.TELEMETRY_COLUMNS)
    row1 = dict(zip(lines[0].split(","), lines[2].split(","), strict=True))
    assert float(row1["t_s"]) == 1.7e9 + DT  # %.17g: the stamp exactly
    assert float(row1["x_m"]) - 4.0 == pytest.approx(1.3e-13, rel=0.05)  # round-off readable
    assert lines[3].split(",")[1] == "nan"
    assert main(["export", str(run.path), "--csv", "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "cars" / "L.csv").read_text() == files[0].read_text()
    assert main(["export", str(tmp_path / "nope"), "--csv"]) == 2


def test_write_json_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "m.json"
    rd.write_json(path, {"x": np.float64(1.5), "n": np.int64(3), "bad": float("nan"),
                         "arr": np.arange(3), "inf": np.inf})
    assert json.loads(path.read_text()) == {"x": 1.5, "n": 3, "bad": None, "arr": [0, 1, 2],
                                            "inf": None}

    def boom(a: object, b: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        rd.write_json(path, {"x": 2})
    assert json.loads(path.read_text())["x"] == 1.5  # old content intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]  # no temp file left
    with pytest.raises(ValueError, match="cannot write"):
        rd.write_json(tmp_path / "o.json", {"x": object()})


# ------------------------------------------------------------------------------ metrics
GUARDS = {"s_min": 0, "reversal": 0, "saturation": 0, "stale_ticks": 0, "rest_entries": 0,
          "resumes": 0}
OUTCOMES = {"accepted": 0, "reordered": 0, "duplicate": 0, "too_old": 0, "invalid": 0,
            "old_incarnation": 0, "full_evicted": 0, "superseded": 0}


def _chain(*cars: tuple[str, str, str | None, float]) -> list[fm.ChainCar]:
    return [fm.ChainCar(c, r, f, d) for c, r, f, d in cars]  # type: ignore[arg-type]


def test_follower_on_delayed_circle_with_offset() -> None:
    t_l = np.arange(0.0, 30.0 + DT / 2, DT)
    t_f = t_l + 0.4e-3  # rows not aligned across cars
    T, d = 0.5, np.array([0.003, -0.004])  # |d| = 5 mm
    lead = circle_car(t_l, circle(t_l), ref_x_m=circle(t_l)[:, 0], ref_y_m=circle(t_l)[:, 1])
    fol = circle_car(t_f, circle(t_f - T) + d)
    chain = _chain(("L", "leader", None, 0.0), ("F", "follower", "L", T))
    m = fm.compute_metrics({"L": lead, "F": fol}, None, chain, eps_s=2.5,
                           blend_window_s=(15.0, 20.0))
    bound = DT**2 / 8 * R * W**2  # h^2/8 max|p''| for the circle
    car = m.cars["F"]
    assert car.interp_error_bound_m == pytest.approx(bound, rel=1e-6)
    for key in ("rms_error_m", "max_error_m", "rms_error_last10s_m", "max_error_blend_m",
                "global_rms_error_m", "global_max_error_m"):
        assert abs(getattr(car, key) - 0.005) <= bound + 1e-12, key
    assert car.blend_window_s == (15.5, 20.5)
    assert m.cars["L"].rms_error_m == pytest.approx(0.0, abs=1e-12)
    assert m.cars["L"].global_rms_error_m is None
    assert m.cars["L"].interp_error_bound_m is None  # |p_L - p*| interpolates nothing
    assert m.chain == ["L", "F"]


def test_chain_local_and_global_errors() -> None:
    t = np.arange(0.0, 12.0, DT)
    T1, T2 = 0.5, 0.3
    d1, d2 = np.array([0.01, 0.0]), np.array([0.0, 0.02])
    lead = circle_car(t, circle(t))
    f1 = circle_car(t, circle(t - T1) + d1)
    f2 = circle_car(t, circle(t - T1 - T2) + d1 + d2)
    chain = _chain(("L", "leader", None, 0.0), ("F1", "follower", "L", T1),
                   ("F2", "follower", "F1", T2))
    # eps = 1 s > T1 + T2: the synthetic paths stay on the circle before t = 0 (no pre-roll)
    m = fm.compute_metrics({"L": lead, "F1": f1, "F2": f2}, None, chain, 1.0)
    series = fm.error_series({"L": lead, "F1": f1, "F2": f2}, chain)
    tol = DT**2 / 8 * R * W**2 + 1e-12
    c2 = m.cars["F2"]
    assert c2.cumulative_delay_s == pytest.approx(0.8)
    assert abs(c2.max_error_m - 0.02) <= tol  # local: |d2|
    assert abs(c2.global_max_error_m - math.hypot(0.01, 0.02)) <= tol  # global: |d1 + d2|
    assert c2.peak_error_ratio == pytest.approx(2.0, rel=1e-4)  # 0.02 / 0.01
    assert m.cars["F1"].peak_error_ratio is None
    assert c2.rms_error_last10s_m is not None  # 12 s run covers the last 10 s
    assert c2.max_error_blend_m is None  # 12 s does not cover [15.8, 20.8]
    s2 = series["F2"]
    assert s2.t_s.shape == s2.error_m.shape == s2.global_error_m.shape == t.shape
    assert np.all(np.isfinite(s2.error_m))
    late = s2.t_s >= 1.0
    np.testing.assert_allclose(s2.error_m[late], 0.02, atol=tol)


def test_preroll_extrapolation_before_first_row() -> None:
    """For t < T the follower's reference is its predecessor's straight pre-roll."""
    t = np.arange(0.0, 3.0, DT)
    th, v, T = 0.7, 0.4, 0.5
    lead = telemetry(t, line_path(t, th=th, v=v), theta_rad=np.full(t.size, th),
                     v_mps=np.full(t.size, v))
    lead["ref_x_m"], lead["ref_y_m"] = lead["x_m"], lead["y_m"]
    d = np.array([0.0, 0.01])
    fol = telemetry(t, line_path(t - T, th=th, v=v) + d)
    chain = _chain(("L", "leader", None, 0.0), ("F", "follower", "L", T))
    m = fm.compute_metrics({"L": lead, "F": fol}, None, chain, eps_s=0.0)
    series = fm.error_series({"L": lead, "F": fol}, chain)
    np.testing.assert_allclose(series["F"].error_m, 0.01, atol=1e-12)  # including t < T
    assert m.cars["F"].max_error_m == pytest.approx(0.01, abs=1e-12)
    assert m.cars["F"].rms_error_last10s_m is None  # 3 s run


def test_predecessor_ends_early_gives_nan_not_error() -> None:
    t = np.arange(0.0, 4.0, DT)
    lead = circle_car(t[t < 2.0], circle(t[t < 2.0]))
    fol = circle_car(t, circle(t - 0.5))
    chain = _chain(("L", "leader", None, 0.0), ("F", "follower", "L", 0.5))
    s = fm.error_series({"L": lead, "F": fol}, chain)["F"]
    assert np.all(np.isnan(s.error_m[t - 0.5 > t[t < 2.0][-1]]))
    assert np.all(np.isfinite(s.error_m[t - 0.5 <= 1.99]))


def test_leader_rms_of_sinusoidal_error() -> None:
    t = np.arange(0.0, 20 * math.pi, DT)
    p = circle(t)
    a = 0.01
    ref = p + np.column_stack([a * np.sin(t), np.zeros_like(t)])
    lead = circle_car(t, p, ref_x_m=ref[:, 0], ref_y_m=ref[:, 1])
    m = fm.compute_metrics({"L": lead}, None, _chain(("L", "leader", None, 0.0)), eps_s=0.0)
    assert m.cars["L"].rms_error_m == pytest.approx(a / math.sqrt(2), rel=1e-4)
    assert m.cars["L"].max_error_m == pytest.approx(a, rel=1e-6)


def test_blend_window_max() -> None:
    t = np.arange(0.0, 40.0, DT)
    err = 0.001 + 0.05 * np.exp(-(((t - 17.0) / 0.1) ** 2)) + 0.2 * (np.abs(t - 30) < 0.01)
    p = circle(t)
    lead = circle_car(t, p, ref_x_m=p[:, 0] + err, ref_y_m=p[:, 1])
    m = fm.compute_metrics({"L": lead}, None, _chain(("L", "leader", None, 0.0)), eps_s=2.5,
                           blend_window_s=(15.0, 20.0))
    car = m.cars["L"]
    assert car.blend_window_s == (15.0, 20.0)
    assert car.max_error_blend_m == pytest.approx(0.051, rel=1e-6)
    assert car.max_error_m == pytest.approx(0.201, rel=1e-6)
    assert car.max_error_last10s_m == pytest.approx(0.201, rel=1e-6)
    # a reference without a blend has no blend window (no figure from a default one)
    plain = fm.compute_metrics({"L": lead}, None, _chain(("L", "leader", None, 0.0)), 2.5)
    assert plain.cars["L"].blend_window_s is None and plain.cars["L"].max_error_blend_m is None


def test_blend_window_comes_from_the_reference() -> None:
    from agents.config import ReferenceConfig

    assert fm.blend_window(ReferenceConfig("paper_blend")) == (15.0, 20.0)
    moved = ReferenceConfig("paper_blend", (("blend_start_s", 2.0), ("blend_end_s", 4.5)))
    assert fm.blend_window(moved) == (2.0, 4.5)
    assert fm.blend_window(ReferenceConfig("circle")) is None


def test_link_loop_and_guard_metrics() -> None:
    n = 101
    t_src = np.arange(n) * 0.01
    lat = (np.arange(n) + 1) * 1e-3  # 1..101 ms
    rows = {
        "seq": np.arange(n, dtype=float),
        "t_source_s": t_src,
        "t_arrival_s": t_src + 0.0002,
        "injected_delay_s": lat - 0.0002,
        "t_receive_s": t_src + lat,
        "dropped": np.zeros(n),
        "duplicate": np.zeros(n),
    }
    lost = {
        "seq": np.arange(n, n + 9, dtype=float), "t_source_s": np.arange(n, n + 9) * 0.01,
        "t_arrival_s": np.arange(n, n + 9) * 0.01, "injected_delay_s": np.full(9, np.nan),
        "t_receive_s": np.full(9, np.nan), "dropped": np.ones(9), "duplicate": np.zeros(9),
    }
    link = {k: np.concatenate([rows[k], lost[k]]) for k in rows}
    t = np.arange(0.0, 2.0, DT)
    stale = np.zeros(t.size)
    stale[500:750] = 1.0
    lead = circle_car(t, circle(t))
    fol = circle_car(t, circle(t - 0.5), stale=stale, mode=stale.copy(),
                     guard_s_min=(np.arange(t.size) < 3).astype(float))
    timing = {
        "F": {
            "tick": np.arange(t.size, dtype=float), "t_s": t,
            "lateness_s": np.linspace(0.0, 1e-4, t.size),
            "compute_s": np.full(t.size, 3e-5),
            "sample_to_actuation_s": np.full(t.size, 4e-5),
            "skipped": (np.arange(t.size) % 500 == 0).astype(float),
        }
    }
    chain = _chain(("L", "leader", None, 0.0), ("F", "follower", "L", 0.5))
    m = fm.compute_metrics(
        {"L": lead, "F": fol}, {("L", "F"): link}, chain, eps_s=0.0, timing=timing,
        guards={"F": GUARDS | {"s_min": 3}, "L": GUARDS | {"saturation": 4}},
        rejected={("L", "F"): {"schema": 2}},
        history_outcomes={"F": OUTCOMES | {"accepted": 101}, "L": {}},
    )
    lk = m.links["L->F"]
    assert (lk.samples, lk.delivered, lk.lost, lk.duplicates) == (110, 101, 9, 0)
    assert lk.loss_ratio == pytest.approx(9 / 110)
    assert lk.latency_p50_s == pytest.approx(0.051)
    assert lk.latency_p99_s == pytest.approx(0.100)
    assert lk.latency_max_s == pytest.approx(0.101)
    assert lk.bus_latency_p50_s == pytest.approx(0.0002)
    assert lk.rejected == {"schema": 2} and lk.rejected_total == 2
    assert lk.stale_s == pytest.approx(0.25, rel=1e-9)
    car = m.cars["F"]
    assert car.guards.model_dump() == GUARDS | {"s_min": 3}
    assert car.guard_ticks.model_dump() == {"s_min": 3, "reversal": 0, "saturation": 0}
    assert car.mode_ticks.model_dump() == {"track": t.size - 250, "stale": 250, "rest": 0,
                                           "diverged": 0}
    assert car.history_outcomes.accepted == 101
    # the leader has no stale or rest mode and no reference history: null, not 0
    lead_m = m.cars["L"]
    assert lead_m.guards.model_dump() == {"s_min": 0, "reversal": 0, "saturation": 4,
                                          "stale_ticks": None, "rest_entries": None,
                                          "resumes": None}
    assert lead_m.mode_ticks.stale is None and lead_m.mode_ticks.rest is None
    assert lead_m.history_outcomes is None
    loop = car.loop
    assert loop.tick_compute_p50_s == pytest.approx(3e-5)
    assert loop.sample_to_actuation_p99_s == pytest.approx(4e-5)
    assert m.cars["L"].loop is None  # no timing for L
    # every number in the metrics is finite or null, and the whole thing is valid JSON
    text = json.dumps(m.model_dump(mode="json"), allow_nan=False)
    assert "NaN" not in text
    # in one process there is no bus and no decoder: no bus latency, transport loss, rejections
    rej = {("L", "F"): {"schema": 2}}
    one = fm.compute_metrics({"L": lead, "F": fol}, {("L", "F"): link}, chain, eps_s=0.0,
                             rejected=rej, kind="inprocess").links["L->F"]
    assert (one.bus_latency_p50_s, one.bus_latency_p99_s, one.lost_in_transport,
            one.rejected, one.rejected_total) == (None, None, None, None, None)
    assert one.latency_p50_s == lk.latency_p50_s and one.samples == lk.samples
    # the virtual clock replays the harness's links, through the cars' decoders
    vir = fm.compute_metrics({"L": lead, "F": fol}, {("L", "F"): link}, chain, eps_s=0.0,
                             rejected=rej, kind="virtual").links["L->F"]
    assert (vir.bus_latency_p50_s, vir.lost_in_transport) == (None, None)
    assert vir.rejected == {"schema": 2} and vir.rejected_total == 2


def test_duplicates_counted_and_included_in_latency() -> None:
    link = {
        "seq": np.array([0.0, 1.0, 1.0]), "t_source_s": np.array([0.0, 0.01, 0.01]),
        "t_arrival_s": np.array([0.0, 0.01, 0.01]), "injected_delay_s": np.array([0, 0, 0.05]),
        "t_receive_s": np.array([0.001, 0.011, 0.06]), "dropped": np.zeros(3),
        "duplicate": np.array([0.0, 0.0, 1.0]),
    }
    lk = fm._link_metrics(link, None, None)
    assert (lk.samples, lk.delivered, lk.duplicates) == (2, 2, 1)
    assert lk.latency_max_s == pytest.approx(0.05)
    assert lk.stale_s is None


@pytest.mark.parametrize(
    "cars, msg",
    [
        (_chain(("A", "follower", "B", 0.5), ("B", "follower", "A", 0.5)), "exactly one leader"),
        (_chain(("L", "leader", None, 0.0), ("F", "follower", "X", 0.5)), "no car has id"),
        (_chain(("L", "leader", None, 0.0), ("F", "follower", "L", -1.0)), "delay_s"),
        (_chain(("L", "leader", None, 0.0), ("A", "follower", "B", 0.1),
                ("B", "follower", "A", 0.1)), "cycle"),
        (_chain(("L", "pilot", None, 0.0)), "role"),
    ],
)
def test_bad_chains(cars: list[fm.ChainCar], msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        fm.chain_info(cars)


def test_chain_from_resolved_dict_and_missing_telemetry() -> None:
    chain = fm.chain_from_json([{"id": "lead", "role": "leader", "delay_s": 0.5},
                                {"id": "f", "role": "follower", "follows": "lead", "delay_s": 0.4}])
    assert chain["f"].delay_s == 0.4 and chain["lead"].delay_s == 0.0
    with pytest.raises(ValueError, match="eps_s"):
        fm.compute_metrics({}, None, chain, eps_s=-1.0)
    with pytest.raises(ValueError, match="no value for cars"):
        fm.compute_metrics({}, None, chain, eps_s={"lead": 1.0})


def test_car_without_telemetry_gives_nulls_not_an_error() -> None:
    """A distributed run where one car process died before its first tick."""
    t = np.arange(0.0, 3.0, DT)
    chain = _chain(("L", "leader", None, 0.0), ("F1", "follower", "L", 0.5),
                   ("F2", "follower", "F1", 0.5))
    tel = {"L": circle_car(t, circle(t)), "F2": circle_car(t, circle(t - 1.0))}
    link = {"seq": np.arange(3.0), "t_source_s": np.arange(3) * 0.01,
            "t_arrival_s": np.arange(3) * 0.01, "injected_delay_s": np.zeros(3),
            "t_receive_s": np.arange(3) * 0.01, "dropped": np.zeros(3), "duplicate": np.zeros(3)}
    m = fm.compute_metrics(tel, {("L", "F1"): link}, chain, eps_s=1.5)  # after D = 1 s
    f1, f2 = m.cars["F1"], m.cars["F2"]
    assert f1.rows == 0 and f1.rms_error_m is None and f1.follows == "L"
    assert f1.t_end_s is None and f1.mode_ticks is None and f1.recoveries is None
    assert f2.rms_error_m is None  # its predecessor F1 has no path
    tol = DT**2 / 8 * R * W**2 + 1e-12
    assert f2.global_max_error_m == pytest.approx(0.0, abs=tol)  # leader is known
    assert m.links["L->F1"].stale_s is None and m.links["L->F1"].samples == 3


def test_tables_keep_round_off_level_differences(tmp_path: Path) -> None:
    """A leader at 4 m tracking p* to 1e-13 m must not read back as 0 or 1e-8 m of error."""
    from formation.rundir.directory import read_table, write_table

    x = np.array([4.0, 4.0 + 1.3e-13, -3.999999999999871])
    ref = np.array([4.0, 4.0, -4.0])
    write_table(tmp_path / "t.parquet", {"t_s": np.arange(3.0), "x_m": x, "ref_x_m": ref},
                ("t_s", "x_m", "ref_x_m"))
    back = read_table(tmp_path / "t.parquet")
    err = back["x_m"] - back["ref_x_m"]
    np.testing.assert_allclose(err, x - ref, rtol=1e-9, atol=1e-16)


def test_samples_lost_in_transport_are_counted_from_sequence_gaps() -> None:
    """Sequence numbers that never arrived leave no row; they are lost all the same."""
    seq = np.array([3.0, 4.0, 7.0, 8.0, 9.0])  # 5 and 6 never reached the receiver
    t = seq * 0.01
    link = {
        "seq": seq, "t_source_s": t, "t_arrival_s": t + 1e-3, "injected_delay_s": np.zeros(5),
        "t_receive_s": t + 1e-3, "dropped": np.array([0.0, 0.0, 0.0, 1.0, 0.0]),
        "duplicate": np.zeros(5),
    }
    lk = fm._link_metrics(link, None, None)
    assert lk.lost_in_transport == 2
    assert (lk.samples, lk.delivered, lk.lost) == (7, 4, 3)
    assert lk.loss_ratio == pytest.approx(3 / 7)


def test_rms_is_time_weighted_when_rows_are_not_uniform() -> None:
    """A loop that skipped deadlines has fewer rows there; each row stands for its own time."""
    t = np.array([0.0, 0.001, 0.002, 0.010, 0.011])  # 8 ms skipped after the third row
    e = np.array([1.0, 1.0, 3.0, 1.0, 1.0])
    rms, mx = fm.window_stats(t, e, 0.0, 0.011)
    w = np.array([0.001, 0.001, 0.008, 0.001, 0.001])
    assert rms == pytest.approx(float(np.sqrt(np.sum(w * e**2) / np.sum(w))))
    assert rms > float(np.sqrt(np.mean(e**2)))  # the plain mean would understate it
    assert mx == 3.0
    u = np.arange(5) * 0.001  # uniform rows: the plain mean
    assert fm.window_stats(u, e, 0.0, 1.0)[0] == pytest.approx(float(np.sqrt(np.mean(e**2))))


@pytest.mark.parametrize(
    "records, msg",
    [
        ([{"id": "L", "role": "leader"}, {"id": "F", "role": "follower", "follows": "L"}],
         "'F': a follower needs 'delay_s'"),
        ([{"id": "L", "role": "leader"}, {"id": "F", "role": "follower", "delay_s": 0.5}],
         "'F': a follower needs 'follows'"),
        ([{"id": "L", "role": "leader"}, {"role": "follower", "follows": "L", "delay_s": 0.5}],
         r"cars\[1\]: no car id"),
        ({"L": {"role": "leader"}, "F": {"role": "follower", "follows": "L", "delay_s": True}},
         "'F': a follower needs 'delay_s'"),
    ],
)
def test_chain_from_json_defaults_nothing(records, msg: str) -> None:
    """A follower's delay or predecessor missing from run JSON is an error, never 0 or None."""
    with pytest.raises(ValueError, match=msg):
        fm.chain_from_json(records)


def test_chunks_arriving_out_of_order_are_merged_in_chunk_order(tmp_path):
    # A lost chunk is put again later (formation.process.delivery): the table keeps chunk order.
    from formation.rundir.directory import ORDER_COLUMN, TableWriter, read_arrow, read_table

    path = tmp_path / "t.parquet"
    w = TableWriter(path, ("t_s", "v"), flush_every=1, chunk_ordered=True)
    chunks = {0: [[0.0, 1.0], [0.1, 2.0]], 1: [[0.2, 3.0], [0.3, 4.0]], 2: [[0.4, 5.0]]}
    for seq in (0, 2, 1):  # chunk 1 lost at first, resent after chunk 2
        w.append_rows(np.array(chunks[seq]), seq)
    parts = read_arrow(path)  # a recording still running: read from its part files
    assert ORDER_COLUMN not in parts.column_names
    assert parts["t_s"].to_pylist() == [0.0, 0.1, 0.2, 0.3, 0.4]
    w.close()
    t = read_table(path)
    assert list(t) == ["t_s", "v"] and t["v"].tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]
    with pytest.raises(ValueError, match="chunk number"):
        TableWriter(tmp_path / "u.parquet", ("a",), chunk_ordered=True).append_rows(
            np.zeros((1, 1)))
