"""Confirmed telemetry delivery (formation/process/delivery.py): the range set, the car's ledger and
the receipt codec. Pure logic; the end-to-end proof is the recorder frozen mid-run
(tests/test_faults.py) and the virtual-clock chain (tests/test_virtual_clock.py)."""

from __future__ import annotations

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation.process.delivery import RESEND_AFTER_S, DeliveryLedger, SeqRanges
from formation.process.telemetry import Receipt, decode_receipt, encode_receipt


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=200), max_size=300))
def test_seq_ranges_hold_exactly_the_numbers_added(numbers):
    r = SeqRanges()
    seen: set[int] = set()
    for n in numbers:
        assert r.add(n) == (n not in seen)
        seen.add(n)
    assert sorted(r) == sorted(seen) and len(r) == len(seen)
    for n in range(-1, 202):
        assert (n in r) == (n in seen)
    ranges = r.ranges()
    assert all(a < b for a, b in ranges)
    assert all(b1 < a2 for (_, b1), (a2, _) in zip(ranges, ranges[1:], strict=False))
    assert SeqRanges.from_ranges(ranges).ranges() == ranges
    for a in range(0, 40, 7):
        for b in range(a, 60, 11):
            assert r.covers(a, b) == all(n in seen for n in range(a, b))


def test_from_ranges_refuses_overlapping_or_empty_ranges():
    for bad in ([[0, 0]], [[3, 5], [4, 8]], [[3, 5], [5, 8]], [[-1, 2]]):
        with pytest.raises(ValueError):
            SeqRanges.from_ranges(bad)


class _Clock:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


def test_ledger_resends_only_what_a_later_receipt_still_lacks():
    clock = _Clock()
    led = DeliveryLedger(mono_fn=clock)
    for seq in range(5):
        led.put(("cars", seq, b"x" * 10))
        clock.t += 0.1
    led.receive({"cars": [[0, 2], [3, 4]]}, final=False)  # 2 and 4 not there (yet)
    assert led.held == 2 and led.due() == []  # too recent to call lost
    clock.t += RESEND_AFTER_S
    led.receive({"cars": [[0, 2], [3, 4]]}, final=False)
    assert [s for _, s, _ in led.due()] == [2, 4]
    assert led.due() == []  # not again at once
    clock.t += 0.5
    led.receive({"cars": [[0, 5]]}, final=False)
    assert led.held == 0 and led.resent == 2
    assert not led.confirmed({"cars": 5})  # no final report confirmed yet
    led.receive({"cars": [[0, 5]]}, final=True)
    assert led.confirmed({"cars": 5}) and not led.confirmed({"cars": 6})
    assert led.confirmed({"cars": 5, "links": 0})  # a table with no chunk needs nothing


def test_ledger_confirms_a_restarted_process_from_its_own_base():
    led = DeliveryLedger(mono_fn=_Clock())
    base = 1_000_000
    led.receive({"cars": [[0, 7], [base, base + 3]]}, final=True)
    assert led.confirmed({"cars": base + 3}, base=base)
    assert not led.confirmed({"cars": base + 4}, base=base)


def test_ledger_is_bounded_and_counts_what_it_gave_up():
    led = DeliveryLedger(mono_fn=_Clock(), max_bytes=1000)
    for seq in range(30):
        led.put(("timing", seq, b"y" * 100))
    assert led.held == 10 and led.unconfirmed_dropped == 20


def test_receipt_round_trip_and_hostile_receipts_are_rejected():
    r = Receipt(car="F1", tables={"cars": [(0, 12), (14, 20)]}, final=True)
    assert decode_receipt(encode_receipt(r)) == r
    bad = [
        b"\xc1", b"", msgpack.packb([1, 2]),
        msgpack.packb({"v": 1, "car": "F1", "tables": {"cars": [[5, 3]]}}),
        msgpack.packb({"v": 1, "car": "F1", "tables": {"cars": [[0, 4], [2, 9]]}}),
        msgpack.packb({"v": 1, "car": "F1", "tables": {"nope": [[0, 1]]}}),
        msgpack.packb({"v": 2, "car": "F1", "tables": {}}),
        msgpack.packb({"v": 1, "car": "F1", "tables": {"cars": [[i, i + 1] for i in
                                                               range(0, 20000, 2)]}}),
        b"\x00" * (2 * 1024 * 1024),
    ]
    for payload in bad:
        assert isinstance(decode_receipt(payload), str), payload[:40]
