"""bus.clock (run clock from the monotonic clock, offset, drift) and bus.keys (key space)."""

from __future__ import annotations

import time

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.clock import RunClock
from bus.keys import RunKeys, new_run_id, validate_id


class FakeClocks:
    """Wall and monotonic clocks that tests move by hand; counts wall reads."""

    def __init__(self, wall: float = 1_700_000_000.0, mono: float = 5000.0) -> None:
        self.wall_s = wall
        self.mono_s = mono
        self.wall_reads = 0

    def wall(self) -> float:
        self.wall_reads += 1
        return self.wall_s

    def mono(self) -> float:
        return self.mono_s

    def advance(self, dt_s: float) -> None:
        self.wall_s += dt_s
        self.mono_s += dt_s


# ----------------------------------------------------------------------------- clock


def test_run_clock_counts_from_the_epoch():
    c = FakeClocks()
    clock = RunClock(c.wall_s - 10.0, wall_fn=c.wall, mono_fn=c.mono)
    assert clock.now() == pytest.approx(10.0, abs=1e-9)
    c.advance(2.5)
    assert clock.now() == pytest.approx(12.5, abs=1e-9)


def test_offset_and_drift():
    c = FakeClocks()
    clock = RunClock(c.wall_s - 10.0, offset_s=0.25, drift_ppm=100.0, wall_fn=c.wall,
                     mono_fn=c.mono)
    c.advance(90.0)
    assert clock.now() == pytest.approx(100.0 * (1 + 100e-6) + 0.25, abs=1e-9)
    slow = RunClock(c.wall_s, drift_ppm=-500.0, wall_fn=c.wall, mono_fn=c.mono)
    c.advance(1000.0)
    assert slow.now() == pytest.approx(1000.0 * (1 - 500e-6), abs=1e-9)


def test_wall_clock_steps_do_not_move_the_run_clock():
    c = FakeClocks()
    clock = RunClock(c.wall_s, wall_fn=c.wall, mono_fn=c.mono)
    c.mono_s += 1.0
    before = clock.now()
    c.wall_s -= 3600.0  # an NTP step backwards
    assert clock.now() == before == pytest.approx(1.0)
    c.wall_s += 7200.0
    assert clock.now() == before
    assert c.wall_reads == 1  # read once, at construction


def test_anchor_uses_the_midpoint_of_two_monotonic_reads():
    reads = iter([100.0, 100.002])
    clock = RunClock(1000.0, wall_fn=lambda: 1000.0, mono_fn=lambda: next(reads))
    # run 0 at mono 100.001
    assert clock.to_mono(0.0) == pytest.approx(100.001, abs=1e-12)
    assert clock.from_mono(100.001) == pytest.approx(0.0, abs=1e-12)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(
    st.floats(-1e5, 1e5),
    st.floats(-60.0, 60.0),
    st.floats(-1e4, 1e4),
)
def test_to_mono_inverts_from_mono(t_run, offset, drift):
    c = FakeClocks()
    clock = RunClock(c.wall_s - 3.0, offset_s=offset, drift_ppm=drift, wall_fn=c.wall,
                     mono_fn=c.mono)
    m = clock.to_mono(t_run)
    assert clock.from_mono(m) == pytest.approx(t_run, abs=1e-6)
    c.mono_s = m
    assert clock.now() == pytest.approx(t_run, abs=1e-6)
    assert clock.seconds_until(t_run) == pytest.approx(0.0, abs=1e-6)


def test_seconds_until_future_and_past():
    c = FakeClocks()
    clock = RunClock(c.wall_s, wall_fn=c.wall, mono_fn=c.mono)
    assert clock.seconds_until(2.0) == pytest.approx(2.0)
    c.advance(3.0)
    assert clock.seconds_until(2.0) == pytest.approx(-1.0)


def test_real_clocks():
    """On the real clocks, now() lies between the wall-clock readings around it (a run that
    started 100 s ago), and to_mono inverts now() between the monotonic readings around it."""
    epoch = time.time() - 100.0
    w_before = time.time()
    clock = RunClock(epoch)
    t0 = clock.now()
    w_after = time.time()
    tol = 1e-3  # wall vs monotonic rate (NTP slews at most 500 ppm) and the anchor's midpoint
    assert w_before - epoch - tol <= t0 <= w_after - epoch + tol
    m_before = time.monotonic()
    t1 = clock.now()
    m_after = time.monotonic()
    assert t1 >= t0
    assert m_before - 1e-6 <= clock.to_mono(t1) <= m_after + 1e-6


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"epoch_unix_s": float("nan")}, "epoch_unix_s"),
        ({"epoch_unix_s": float("inf")}, "epoch_unix_s"),
        ({"epoch_unix_s": True}, "epoch_unix_s"),
        ({"epoch_unix_s": "1"}, "epoch_unix_s"),
        ({"epoch_unix_s": 1.0, "offset_s": float("nan")}, "offset_s"),
        ({"epoch_unix_s": 1.0, "drift_ppm": -1e6}, "drift_ppm"),
        ({"epoch_unix_s": 1.0, "drift_ppm": float("inf")}, "drift_ppm"),
    ],
)
def test_clock_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RunClock(**kwargs)


# ----------------------------------------------------------------------------- keys


def test_key_layout():
    k = RunKeys("run1")
    assert k.root == "formation/run1"
    assert k.pose("car1") == "formation/run1/car/car1/pose"
    assert k.status("car1") == "formation/run1/car/car1/status"
    assert k.telemetry("car1") == "formation/run1/car/car1/telemetry"
    assert k.control() == "formation/run1/control"
    assert k.liveliness("car1") == "formation/run1/alive/car1"
    assert k.liveliness_all() == "formation/run1/alive/*"
    assert k.poses_all() == "formation/run1/car/*/pose"
    assert RunKeys("r", prefix="lab/fleet").pose("c") == "lab/fleet/r/car/c/pose"


def _concrete(k: RunKeys, cars: list[str]) -> list[str]:
    out = [k.control()]
    for c in cars:
        out += [k.pose(c), k.status(c), k.telemetry(c), k.liveliness(c)]
    return out


def _patterns(k: RunKeys) -> list[str]:
    return [k.poses_all(), k.status_all(), k.telemetry_all(), k.liveliness_all(), k.all()]


def test_keys_are_valid_zenoh_keys_and_patterns_match_their_own_kind():
    k = RunKeys(new_run_id())
    cars = ["car0", "car_1", "leader-A"]
    keys = _concrete(k, cars)
    assert len(set(keys)) == len(keys)
    for key in keys:
        zenoh.KeyExpr(key)  # raises on an invalid key expression
        assert "*" not in key
        assert k.car_of(key) in (*cars, None)
    for c in cars:
        assert zenoh.KeyExpr(k.poses_all()).intersects(zenoh.KeyExpr(k.pose(c)))
        assert not zenoh.KeyExpr(k.poses_all()).intersects(zenoh.KeyExpr(k.status(c)))
        assert zenoh.KeyExpr(k.liveliness_all()).intersects(zenoh.KeyExpr(k.liveliness(c)))
        assert not zenoh.KeyExpr(k.liveliness_all()).intersects(zenoh.KeyExpr(k.pose(c)))


@pytest.mark.parametrize(("a", "b"), [("r1", "r2"), ("r1", "r1-x"), ("r1", "r10")])
def test_two_runs_never_share_keys(a, b):
    ka, kb = RunKeys(a), RunKeys(b)
    cars = ["car1", "car2"]
    keys_a, keys_b = _concrete(ka, cars), _concrete(kb, cars)
    assert not set(keys_a) & set(keys_b)
    for pattern in _patterns(ka):
        for key in keys_b:
            assert not zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(key)), (pattern, key)
    for pattern in _patterns(kb):
        for key in keys_a:
            assert not zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(key)), (pattern, key)


def test_car_of():
    k = RunKeys("run1")
    assert k.car_of(k.pose("c7")) == "c7"
    assert k.car_of(k.liveliness("c7")) == "c7"
    assert k.car_of(k.status("c7")) == "c7"
    assert k.car_of(k.control()) is None
    assert k.car_of(RunKeys("run2").pose("c7")) is None
    assert k.car_of("formation/run1/car/c7/other") is None
    assert k.car_of("formation/run1/car/*/pose") is None


@pytest.mark.parametrize(
    "bad", ["", "a/b", "a*", "*", "**", "$x", "a$*b", "a#", "a?b", "a b", "a\n", "é", "@a",
            "x" * 65]
)
def test_invalid_ids_are_refused_with_a_clear_error(bad):
    with pytest.raises(ValueError, match="run_id"):
        RunKeys(bad)
    with pytest.raises(ValueError, match="car_id"):
        RunKeys("run1").pose(bad)
    with pytest.raises(ValueError, match="car_id"):
        RunKeys("run1").liveliness(bad)


@pytest.mark.parametrize("bad", [None, 1, b"car"])
def test_non_string_ids_are_refused(bad):
    with pytest.raises(ValueError, match="must be a str"):
        validate_id(bad, "car_id")


@pytest.mark.parametrize("prefix", ["", "a//b", "/a", "a/", "a*", "a/$b"])
def test_invalid_prefix(prefix):
    with pytest.raises(ValueError, match="prefix"):
        RunKeys("run1", prefix=prefix)


def test_error_names_the_offending_character():
    with pytest.raises(ValueError, match=r"found '\*'"):
        validate_id("car*", "car_id")


def test_new_run_id():
    fixed = new_run_id(time_fn=lambda: 1_700_000_000.0, suffix="abc")
    assert fixed == "20231114-221320-abc"
    a, b = new_run_id(), new_run_id()
    assert a != b
    for rid in (a, b):
        assert validate_id(rid, "run_id") == rid
        RunKeys(rid)
    with pytest.raises(ValueError, match="suffix"):
        new_run_id(suffix="a/b")
