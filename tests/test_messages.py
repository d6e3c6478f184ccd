"""bus.messages: round trips, hostile payloads (each rejected for the right, counted reason),
agreement of the fast decoder with the pydantic reference, rate-limited rejection logging."""

from __future__ import annotations

import logging
import math

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from bus.messages import (
    MAX_PAYLOAD_BYTES,
    WIRE_FIELDS,
    Control,
    PoseSample,
    Rejection,
    RejectionCounter,
    RejectReason,
    Status,
    Telemetry,
    decode,
    decode_pose,
    decode_pose_validated,
    encode,
)

SETTINGS = settings(
    derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
MANY = settings(SETTINGS, max_examples=500)

ids = st.text(
    "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-", min_size=1, max_size=64
)
coords = st.floats(-1e6, 1e6, allow_nan=False)
times = st.floats(-1e9, 1e9, allow_nan=False)
seqs = st.integers(0, 2**63 - 1)
poses = st.builds(PoseSample, car_id=ids, incarnation=seqs, seq=seqs, t_source_s=times,
                  x_m=coords, y_m=coords)


def _pack(*fields, tag="P", version=1) -> bytes:
    return msgpack.packb([tag, version, *fields])


GOOD = ("car1", 7, 1.5, 2.0, -3.0)


def _pose(payload, car="car1", t_min=None, t_max=None):
    """decode_pose, checked to agree with the pydantic reference on every call."""
    fast = decode_pose(payload, car, t_min, t_max)
    ref = decode_pose_validated(payload, car, t_min, t_max)
    assert type(fast) is type(ref)
    if isinstance(fast, Rejection):
        assert fast.reason == ref.reason, (fast, ref)
    else:
        assert fast == ref and fast.model_dump() == ref.model_dump()
    return fast


def _reason(result) -> RejectReason:
    assert isinstance(result, Rejection), result
    return result.reason


# ----------------------------------------------------------------------------- schema


def test_pose_sample_schema_has_only_position_fields():
    assert set(PoseSample.model_fields) == {"schema_version", "car_id", "incarnation", "seq",
                                            "t_source_s", "x_m", "y_m"}
    assert WIRE_FIELDS[PoseSample] == ("car_id", "incarnation", "seq", "t_source_s", "x_m", "y_m")
    with pytest.raises(ValidationError, match="heading"):
        PoseSample(car_id="a", seq=0, t_source_s=0.0, x_m=0.0, y_m=0.0, heading=1.0)
    with pytest.raises(ValidationError, match="seq"):
        PoseSample(car_id="a", seq=-1, t_source_s=0.0, x_m=0.0, y_m=0.0)


def test_wire_format_is_a_compact_array():
    p = PoseSample(car_id="car1", seq=7, t_source_s=1.5, x_m=2.0, y_m=-3.0)
    b = encode(p)
    assert len(b) == 38  # version 1 was 37 bytes; the incarnation 0 adds one
    assert msgpack.unpackb(b) == ["P", 2, "car1", 0, 7, 1.5, 2.0, -3.0]
    q = PoseSample(car_id="car1", incarnation=2**62, seq=7, t_source_s=1.5, x_m=2.0, y_m=-3.0)
    assert len(encode(q)) == 46 and _pose(encode(q)) == q


def test_version_1_pose_is_still_decoded_as_incarnation_0():
    got = _pose(_pack(*GOOD, version=1))
    assert isinstance(got, PoseSample)
    assert got.schema_version == 1 and got.incarnation == 0 and got.seq == 7
    assert (got.t_source_s, got.x_m, got.y_m) == (1.5, 2.0, -3.0)
    assert decode(_pack(*GOOD, version=1), PoseSample) == got


@pytest.mark.parametrize("inc, reason", [
    (-1, RejectReason.OUT_OF_RANGE), (2**63, RejectReason.OUT_OF_RANGE),
    (1.0, RejectReason.WRONG_TYPE), (True, RejectReason.WRONG_TYPE),
    ("1", RejectReason.WRONG_TYPE), (None, RejectReason.WRONG_TYPE),
])
def test_version_2_incarnation_is_validated(inc, reason):
    assert _reason(_pose(_pack("car1", inc, 7, 1.5, 2.0, -3.0, version=2))) is reason


def test_control_start_requires_epoch():
    with pytest.raises(ValidationError, match="epoch_unix_s"):
        Control(kind="start", run_id="r1")
    assert Control(kind="stop", run_id="r1").epoch_unix_s is None


def test_largest_status_fits_the_size_limit():
    s = Status(car_id="c" * 64, state="stopping", t_s=-1e9, message="\U0001f697" * 200)
    assert len(encode(s)) <= MAX_PAYLOAD_BYTES
    assert decode(encode(s), Status) == s


# ----------------------------------------------------------------------------- round trips


@MANY
@given(poses)
def test_pose_round_trip(p):
    b = encode(p)
    got = _pose(b, p.car_id)
    assert got == p
    assert type(got.t_source_s) is float and type(got.seq) is int
    assert got.model_fields_set == p.model_fields_set
    assert decode(b, PoseSample) == p


@settings(SETTINGS, max_examples=300)
@given(
    st.one_of(
        st.builds(Status, car_id=ids, state=st.sampled_from(
            ["starting", "ready", "running", "stale", "resting", "stopping", "stopped",
             "failed"]), t_s=times, message=st.text(max_size=200)),
        st.builds(Telemetry, car_id=ids, t_s=times,
                  error_m=st.none() | st.floats(0, 1e6), mode=st.sampled_from(
                      ["track", "stale", "rest", "idle"]), tick_rate_hz=st.floats(0, 1e6),
                  rx_rate_hz=st.floats(0, 1e6)),
        st.builds(Control, kind=st.just("start"), run_id=ids,
                  epoch_unix_s=st.floats(1.0, 1e11), t_start_s=st.none() | times),
        st.builds(Control, kind=st.just("stop"), run_id=ids),
    )
)
def test_other_messages_round_trip(m):
    assert decode(encode(m), type(m)) == m
    other = PoseSample if not isinstance(m, PoseSample) else Status
    assert _reason(decode(encode(m), other)) is RejectReason.WRONG_MESSAGE


def test_int_is_accepted_for_a_float_and_becomes_float():
    got = _pose(_pack("car1", 0, 1, 2, 3))
    assert isinstance(got, PoseSample)
    assert (got.t_source_s, got.x_m, got.y_m) == (1.0, 2.0, 3.0)
    assert type(got.x_m) is float


def test_bytes_like_payloads_are_accepted():
    b = _pack(*GOOD)
    assert isinstance(decode_pose(bytearray(b), "car1"), PoseSample)
    assert isinstance(decode_pose(memoryview(b), "car1"), PoseSample)


# ----------------------------------------------------------------------------- hostile input


@MANY
@given(st.binary(max_size=2 * MAX_PAYLOAD_BYTES))
def test_random_bytes_never_raise(b):
    r = _pose(b)
    if len(b) > MAX_PAYLOAD_BYTES:
        assert _reason(r) is RejectReason.TOO_LARGE
    for model in (Status, Telemetry, Control, PoseSample):
        assert isinstance(decode(b, model), model | Rejection)


@MANY
@given(poses, st.data())
def test_every_truncation_is_truncated(p, data):
    b = encode(p)
    k = data.draw(st.integers(0, len(b) - 1))
    assert _reason(_pose(b[:k], p.car_id)) is RejectReason.TRUNCATED


@SETTINGS
@given(poses, st.binary(min_size=1, max_size=8))
def test_trailing_bytes_are_not_msgpack(p, tail):
    assert _reason(_pose(encode(p) + tail, p.car_id)) is RejectReason.NOT_MSGPACK


@MANY
@given(st.integers(-(2**63), 2**64 - 1).filter(lambda v: v not in (1, 2)))
def test_wrong_schema_version(v):
    assert _reason(_pose(_pack(*GOOD, version=v))) is RejectReason.SCHEMA_VERSION


@pytest.mark.parametrize("v", [True, 1.0, "1", None, [1]])
def test_schema_version_of_wrong_type(v):
    assert _reason(_pose(_pack(*GOOD, version=v))) is RejectReason.WRONG_TYPE


def test_future_version_with_other_fields_is_a_version_rejection():
    assert _reason(_pose(_pack("car1", 1, version=3))) is RejectReason.SCHEMA_VERSION


_non_finite = st.sampled_from([math.nan, math.inf, -math.inf])


@MANY
@given(_non_finite, st.integers(2, 4), coords)
def test_non_finite_values(bad, index, ok):
    fields = ["car1", 3, ok, ok, ok]
    fields[index] = bad
    assert _reason(_pose(_pack(*fields))) is RejectReason.NON_FINITE


@MANY
@given(ids.filter(lambda s: s != "car1"), poses)
def test_wrong_car_id(other, p):
    b = encode(p.model_copy(update={"car_id": other}))
    assert _reason(_pose(b, "car1")) is RejectReason.CAR_ID


@pytest.mark.parametrize("car", ["", "car/1", "c*", "a" * 65, "car1 "])
def test_malformed_car_id_is_a_car_id_rejection(car):
    assert _reason(_pose(_pack(car, 0, 0.0, 0.0, 0.0))) is RejectReason.CAR_ID
    # even when the caller expects that same malformed id
    assert _reason(_pose(_pack(car, 0, 0.0, 0.0, 0.0), car)) is RejectReason.CAR_ID


@MANY
@given(
    st.one_of(
        st.floats(1e9, 1e300, exclude_min=True), st.floats(-1e300, -1e9, exclude_max=True)
    )
)
def test_absurd_times_out_of_range(t):
    assert _reason(_pose(_pack("car1", 0, t, 0.0, 0.0))) is RejectReason.OUT_OF_RANGE


@MANY
@given(times, st.floats(0.0, 1e3), st.floats(1e-9, 1e3))
def test_time_window(t0, half, outside):
    lo, hi = t0 - half, t0 + half
    assert isinstance(_pose(_pack("car1", 0, t0, 0.0, 0.0), "car1", lo, hi), PoseSample)
    for t in (lo - outside - half * 1e-9, hi + outside + half * 1e-9):
        if lo <= t <= hi or abs(t) > 1e9:
            continue  # rounding at huge magnitudes; covered by test_absurd_times
        assert _reason(_pose(_pack("car1", 0, t, 0.0, 0.0), "car1", lo, hi)) is (
            RejectReason.OUT_OF_RANGE
        )


@MANY
@given(
    st.one_of(st.floats(1e6, 1e300, exclude_min=True), st.floats(-1e300, -1e6, exclude_max=True),
              st.integers(10**6 + 1, 2**64 - 1), st.integers(-(2**63), -(10**6) - 1)),
    st.booleans(),
)
def test_position_out_of_range(v, on_x):
    fields = ["car1", 0, 0.0, v if on_x else 0.0, 0.0 if on_x else v]
    assert _reason(_pose(_pack(*fields))) is RejectReason.OUT_OF_RANGE


@MANY
@given(st.one_of(st.integers(-(2**63), -1), st.integers(2**63, 2**64 - 1)))
def test_seq_out_of_range(seq):
    assert _reason(_pose(_pack("car1", seq, 0.0, 0.0, 0.0))) is RejectReason.OUT_OF_RANGE


@SETTINGS
@given(st.integers(MAX_PAYLOAD_BYTES + 1, 64 * 1024))
def test_huge_payloads_rejected_unparsed(n):
    b = _pack("car1", 0, 0.0, 0.0, 0.0, "x" * n)  # would be valid msgpack
    assert _reason(_pose(b)) is RejectReason.TOO_LARGE
    assert _reason(decode(b, Status)) is RejectReason.TOO_LARGE


@SETTINGS
@given(st.integers(1, 900), st.integers(0, 4))
def test_deeply_nested_structures(depth, index):
    nested = b"\x91" * depth + b"\x01"
    fields = [msgpack.packb(x) for x in GOOD]
    fields[index] = nested
    b = b"\x97" + msgpack.packb("P") + b"\x01" + b"".join(fields)
    assert len(b) <= MAX_PAYLOAD_BYTES
    assert _reason(_pose(b)) is RejectReason.WRONG_TYPE
    assert _reason(_pose(nested)) is RejectReason.WRONG_TYPE


def test_nesting_beyond_msgpack_stack_is_too_deep():
    b = b"\x91" * 1500 + b"\x01"
    assert _reason(decode(b, Status, max_bytes=4096)) is RejectReason.TOO_DEEP
    assert _reason(_pose(b)) is RejectReason.TOO_LARGE


_WRONG = {
    0: [1, 1.0, True, None, b"car1", ["car1"], {"c": 1}],  # car_id
    1: [True, False, 1.0, "1", None, b"\x01", [1]],  # seq
    2: [True, "1.0", None, b"", [1.0], {"t": 1}],  # t_source_s
    3: [False, "2.0", None, [2.0]],  # x_m
    4: [True, "x", None, {}],  # y_m
}


@pytest.mark.parametrize(
    ("index", "value"), [(i, v) for i, vs in _WRONG.items() for v in vs]
)
def test_wrong_field_types(index, value):
    fields = list(GOOD)
    fields[index] = value
    assert _reason(_pose(_pack(*fields))) is RejectReason.WRONG_TYPE


@pytest.mark.parametrize(
    ("obj", "reason"),
    [
        ({"car_id": "car1"}, RejectReason.WRONG_TYPE),  # a map
        ("P", RejectReason.WRONG_TYPE),
        (1, RejectReason.WRONG_TYPE),
        ([], RejectReason.WRONG_TYPE),
        (["P"], RejectReason.WRONG_TYPE),
        (["X", 1, *GOOD], RejectReason.WRONG_TYPE),  # unknown tag
        ([1, 1, *GOOD], RejectReason.WRONG_TYPE),
        (["S", 1, *GOOD], RejectReason.WRONG_MESSAGE),
        (["C", 1, *GOOD], RejectReason.WRONG_MESSAGE),
        (["P", 1, *GOOD[:-1]], RejectReason.WRONG_TYPE),  # too few fields
        (["P", 1, *GOOD, 0.0], RejectReason.WRONG_TYPE),  # too many
        (["P", 1, *GOOD[:2], msgpack.ExtType(5, b"x"), 0.0, 0.0], RejectReason.WRONG_TYPE),
    ],
)
def test_wrong_structure(obj, reason):
    assert _reason(_pose(msgpack.packb(obj))) is reason


@pytest.mark.parametrize("payload", [None, "P", 1, object()])
def test_non_bytes_payload_never_raises(payload):
    assert _reason(decode_pose(payload, "car1")) is RejectReason.NOT_MSGPACK  # type: ignore
    assert _reason(decode(payload, Status)) is RejectReason.NOT_MSGPACK  # type: ignore


def test_invalid_utf8_is_not_msgpack():
    b = b"\x97\xa1P\x01\xa2\xff\xfe" + msgpack.packb(7) + msgpack.packb(1.0) * 3
    assert _reason(_pose(b)) is RejectReason.NOT_MSGPACK


def test_priority_of_reasons():
    # wrong type beats car id beats non-finite beats out of range
    assert _reason(_pose(_pack("car9", True, math.nan, 2e6, 0.0))) is RejectReason.WRONG_TYPE
    assert _reason(_pose(_pack("car9", -1, math.nan, 2e6, 0.0))) is RejectReason.CAR_ID
    assert _reason(_pose(_pack("car1", -1, math.nan, 2e6, 0.0))) is RejectReason.NON_FINITE
    assert _reason(_pose(_pack("car1", -1, 0.0, 2e6, 0.0))) is RejectReason.OUT_OF_RANGE


# ----------------------------------------------------------------------------- agreement

_atoms = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.binary(max_size=4), st.lists(st.integers(0, 3), max_size=2),
    st.dictionaries(st.text(max_size=2), st.integers(0, 3), max_size=1),
)
_field = {
    "car": st.one_of(st.sampled_from(["car1", "car2", "", "a/b"]), _atoms),
    "seq": st.one_of(st.integers(-5, 2**64 - 1), _atoms),
    "num": st.one_of(st.floats(-2e6, 2e6), st.integers(-(2**63), 2**64 - 1), _atoms),
}


@settings(SETTINGS, max_examples=1200)
@given(
    st.one_of(st.sampled_from(["P", "S"]), _atoms),
    st.one_of(st.just(1), _atoms),
    st.tuples(_field["car"], _field["seq"], _field["num"], _field["num"], _field["num"]),
    st.integers(-1, 1),
    st.none() | st.floats(-2e6, 2e6),
    st.none() | st.floats(-2e6, 2e6),
)
def test_fast_decoder_agrees_with_pydantic_reference(tag, version, fields, extra, lo, hi):
    f = list(fields)
    if extra < 0:
        f = f[:-1]
    elif extra > 0:
        f = [*f, 0.0]
    payload = msgpack.packb([tag, version, *f])
    _pose(payload, "car1", lo, hi)  # asserts agreement


@settings(SETTINGS, max_examples=1000)
@given(st.binary(max_size=64), st.data())
def test_agreement_on_mutated_valid_payloads(noise, data):
    b = bytearray(_pack(*GOOD))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] = data.draw(st.integers(0, 255))
    _pose(bytes(b))
    _pose(bytes(b) + noise)


# ----------------------------------------------------------------------------- generic decode


@pytest.mark.parametrize(
    ("model", "fields", "reason"),
    [
        (Status, ["c1", "flying", 0.0, ""], RejectReason.INVALID),
        (Status, ["c1", "ready", 0.0, "x" * 201], RejectReason.OUT_OF_RANGE),
        (Status, ["c1", "ready", math.nan, ""], RejectReason.NON_FINITE),
        (Status, ["c1", 3, 0.0, ""], RejectReason.INVALID),  # not one of the states
        (Status, ["c1", "ready", 0.0, 3], RejectReason.WRONG_TYPE),
        (Status, ["c/1", "ready", 0.0, ""], RejectReason.INVALID),
        (Telemetry, ["c1", 0.0, -1.0, "track", 0.0, 0.0], RejectReason.OUT_OF_RANGE),
        (Telemetry, ["c1", 0.0, None, "track", True, 0.0], RejectReason.WRONG_TYPE),
        (Control, ["start", "r1", None, None], RejectReason.INVALID),
        (Control, ["launch", "r1", 1.7e9, None], RejectReason.INVALID),
        (Control, ["start", "r1", math.inf, None], RejectReason.NON_FINITE),
    ],
)
def test_generic_decode_rejections(model, fields, reason):
    tag = {Status: "S", Telemetry: "T", Control: "C"}[model]
    assert _reason(decode(_pack(*fields, tag=tag), model)) is reason


def test_generic_decode_of_unknown_model():
    assert _reason(decode(b"\x90", dict)) is RejectReason.WRONG_MESSAGE  # type: ignore


def test_encode_unknown_model_raises():
    with pytest.raises(ValueError, match="wire format"):
        encode(Rejection(RejectReason.INVALID))  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- counter


def test_rejection_counter_counts_and_rate_limits(caplog):
    now = [0.0]
    counter = RejectionCounter("link a->b", log_interval_s=10.0, time_fn=lambda: now[0])
    payloads = {
        RejectReason.TRUNCATED: _pack(*GOOD)[:5],
        RejectReason.CAR_ID: _pack("car2", *GOOD[1:]),
        RejectReason.TOO_LARGE: b"\x00" * 2000,
    }
    with caplog.at_level(logging.WARNING, logger="bus.messages"):
        for k in range(100):
            now[0] = k * 0.1  # 10 s in all
            for reason, b in payloads.items():
                r = decode_pose(b, "car1")
                assert _reason(r) is reason
                counter.add(r)
        assert counter.counts == {r.value: 100 for r in payloads}
        assert counter.total == 300
        assert counter.log_lines == 3  # one per reason: the interval has not elapsed
        now[0] = 10.0
        counter.add(decode_pose(payloads[RejectReason.CAR_ID], "car1"))
    assert counter.log_lines == 4
    lines = [rec.getMessage() for rec in caplog.records if rec.name == "bus.messages"]
    assert len(lines) == 4
    assert "rejected 100 payload(s) as car_id" in lines[-1]  # 99 suppressed + this one
    assert "link a->b" in lines[-1]


def test_rejection_counter_rejects_bad_interval():
    with pytest.raises(ValueError, match="log_interval_s"):
        RejectionCounter(log_interval_s=-1.0)


def test_fast_decoded_sample_behaves_like_a_validated_model():
    b = _pack("car1", 0, 7, 1.5, 2.0, -3.0, version=2)
    fast = decode_pose(b, "car1")
    ref = decode_pose_validated(b, "car1")
    assert isinstance(fast, PoseSample) and fast == ref
    assert hash(fast) == hash(ref)
    assert repr(fast) == repr(ref)
    assert fast.model_dump() == ref.model_dump()
    with pytest.raises(ValidationError):
        fast.x_m = 0.0  # type: ignore[misc]
    moved = fast.model_copy(update={"x_m": 9.0})
    assert moved.x_m == 9.0 and fast.x_m == 2.0
    assert encode(fast) == b
