"""The one link-log implementation (linklog.LinkLog) that the harness and the bus share."""

from __future__ import annotations

import math

import numpy as np

from linklog import LINK_COLUMNS, LinkLog


def test_rows_receipts_and_take() -> None:
    log = LinkLog()
    r0 = log.add(0, 0.01, 0.011, 0.05)  # delivered later
    r1 = log.add(1, 0.02, 0.021, math.nan, dropped=True)
    r2 = log.add(1, 0.02, 0.021, 0.07, duplicate=True)
    assert (r0, r1, r2, len(log)) == (0, 1, 2, 3)
    log.received(r0, 0.061)
    t = log.table()
    assert tuple(t) == LINK_COLUMNS
    np.testing.assert_array_equal(t["seq"], [0, 1, 1])
    np.testing.assert_array_equal(t["dropped"], [0, 1, 0])
    np.testing.assert_array_equal(t["duplicate"], [0, 0, 1])
    assert t["seq"].dtype == np.int64 and t["t_receive_s"].dtype == np.float64
    np.testing.assert_array_equal(t["t_receive_s"], [0.061, math.nan, math.nan])
    assert len(log) == 3  # table() keeps the rows
    taken = log.take()
    np.testing.assert_array_equal(taken["injected_delay_s"], [0.05, math.nan, 0.07])
    assert len(log) == 0 and log.take()["seq"].size == 0


def test_take_settled_keeps_row_order_and_indices() -> None:
    log = LinkLog()
    r0 = log.add(0, 0.00, 0.00, 0.03)  # in flight
    log.add(1, 0.01, 0.01, math.nan, dropped=True)
    r2 = log.add(2, 0.02, 0.02, 0.0)
    log.received(r2, 0.02)
    assert log.take_settled()["seq"].size == 0  # row 0 is not settled: nothing may pass it
    log.received(r0, 0.03)
    np.testing.assert_array_equal(log.take_settled()["seq"], [0, 1, 2])
    r3 = log.add(3, 0.03, 0.03, 0.05)
    assert r3 == 3  # indices count the rows already taken
    r4 = log.add(4, 0.04, 0.04, 0.0)
    log.received(r4, 0.04)
    assert log.take_settled()["seq"].size == 0
    last = log.take_settled(final=True)
    np.testing.assert_array_equal(last["seq"], [3, 4])
    np.testing.assert_array_equal(last["t_receive_s"], [math.nan, 0.04])
    assert len(log) == 0
