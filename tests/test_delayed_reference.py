"""Tests of agents/delayed_reference.py: history rules, the two-sided fit, staleness."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.config import ReconstructionOptions
from agents.delayed_reference import (
    EXTRAPOLATION_MAX_DEGREE,
    DelayedReference,
    InsertOutcome,
    PositionSample,
    ReferenceHistory,
)

OPTS = ReconstructionOptions()
DT = 0.01  # 100 Hz


def cubic(t: float) -> tuple[np.ndarray, np.ndarray]:
    """A cubic-in-time path and its exact derivative (m, m/s)."""
    p = np.array(
        [1.0 + 2.0 * t - 0.5 * t**2 + 0.3 * t**3, -1.0 + 0.1 * t + 0.7 * t**2 - 0.2 * t**3]
    )
    dp = np.array([2.0 - t + 0.9 * t**2, 0.1 + 1.4 * t - 0.6 * t**2])
    return p, dp


def circle(t: float, r: float = 4.0, w: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    p = np.array([r * math.cos(w * t), r * math.sin(w * t)])
    dp = np.array([-r * w * math.sin(w * t), r * w * math.cos(w * t)])
    return p, dp


def samples(path, times, seq0: int = 0) -> list[PositionSample]:
    out = []
    for i, t in enumerate(times):
        p, _ = path(float(t))
        out.append(PositionSample(seq0 + i, float(t), float(t) + 0.001, float(p[0]), float(p[1])))
    return out


def filled(path, times, opts: ReconstructionOptions = OPTS) -> ReferenceHistory:
    h = ReferenceHistory(opts)
    for s in samples(path, times):
        assert h.insert(s).accepted
    return h


def same(a: DelayedReference, b: DelayedReference) -> bool:
    return (
        np.array_equal(a.p, b.p)
        and np.array_equal(a.dp, b.dp)
        and (a.stale, a.stale_for_s, a.extrapolated_s, a.n_used, a.valid)
        == (b.stale, b.stale_for_s, b.extrapolated_s, b.n_used, b.valid)
    )


# ------------------------------------------------------------------------------------------ fit
def test_cubic_path_is_reproduced_exactly_with_jittered_times():
    rng = np.random.default_rng(1)
    times = np.arange(0, 300) * DT + rng.uniform(-0.003, 0.003, 300)
    h = filled(cubic, times)
    worst_p = worst_dp = 0.0
    for tq in np.linspace(times[0], times[-1], 577):
        r = h.evaluate(tq)
        p, dp = cubic(tq)
        assert r.valid and not r.stale and r.n_used >= 4
        worst_p = max(worst_p, float(np.max(np.abs(r.p - p))))
        worst_dp = max(worst_dp, float(np.max(np.abs(r.dp - dp))))
    assert worst_p < 1e-9
    assert worst_dp < 1e-9


def test_fit_uses_both_sides_of_the_query():
    h = filled(cubic, np.arange(0, 200) * DT)
    r = h.evaluate(1.005)  # +-50 ms at 100 Hz: 0.96..1.05 -> 10 samples
    assert r.n_used == 10


def test_circle_at_100hz_errors_are_tiny_and_beat_linear_interpolation():
    times = np.arange(0, 2001) * DT
    h = filled(circle, times)
    fit_p, fit_dp, lin_p, lin_dp = [], [], [], []
    for tq in np.arange(1.0, 19.0, 0.0137):
        r = h.evaluate(tq)
        p, dp = circle(tq)
        fit_p.append(np.linalg.norm(r.p - p))
        fit_dp.append(np.linalg.norm(r.dp - dp))
        i = int(np.searchsorted(times, tq)) - 1
        a, _ = circle(times[i])
        b, _ = circle(times[i + 1])
        s = (tq - times[i]) / DT
        lin_p.append(np.linalg.norm(a + s * (b - a) - p))
        lin_dp.append(np.linalg.norm((b - a) / DT - dp))
    assert max(fit_p) < 1e-7  # m; bias ~ R w^4 h^4 / 24
    assert max(fit_dp) < 1e-5  # m/s
    assert max(lin_p) > 100 * max(fit_p)
    assert max(lin_dp) > 100 * max(fit_dp)


def test_gap_in_the_samples_is_bridged_by_widening():
    times = np.array([t for t in np.arange(0, 300) * DT if not 1.0 <= t <= 1.3])
    assert OPTS.max_gap_s > 0.31
    h = filled(cubic, times)  # a 0.31 s gap, within the default max_gap_s: bridged
    r = h.evaluate(1.15)  # nothing within +-50 ms
    p, dp = cubic(1.15)
    assert not r.stale and r.n_used >= 4
    assert np.max(np.abs(r.p - p)) < 1e-9
    assert np.max(np.abs(r.dp - dp)) < 1e-9


def test_a_gap_longer_than_max_gap_is_not_fitted_across():
    times = np.array([t for t in np.arange(0, 300) * DT if not 1.0 <= t <= 1.3])
    opts = replace(OPTS, max_gap_s=0.25)
    h = filled(cubic, times, opts)
    t_left = float(times[times < 1.0].max())
    t_right = float(times[times > 1.3].min())
    # Inside the gap: stale from its left side, as if the samples after it had not come yet.
    far = ReferenceHistory(opts)
    for k, t in enumerate(times[times < 1.0]):
        p, _ = cubic(t)
        far.insert(PositionSample(k, float(t), float(t), float(p[0]), float(p[1])))
    for tq in (1.05, 1.15, 1.29):
        r, r_ref = h.evaluate(tq), far.evaluate(tq)
        assert r.stale and math.isclose(r.stale_for_s, tq - t_left, abs_tol=1e-12)
        np.testing.assert_array_equal(r.p, r_ref.p)
        np.testing.assert_array_equal(r.dp, r_ref.dp)
    # At and just after the first sample past the gap: fresh, fitted from the right side only
    # (a cubic through samples of a cubic: exact), not from a chord across the gap.
    for tq in (t_right, t_right + 0.003):
        r = h.evaluate(tq)
        p, dp = cubic(tq)
        assert not r.stale and r.n_used >= 4
        assert np.max(np.abs(r.p - p)) < 1e-9 and np.max(np.abs(r.dp - dp)) < 1e-7


def test_too_few_samples_lower_the_degree():
    line = lambda t: (np.array([2.0 * t, 1.0 - t]), np.array([2.0, -1.0]))  # noqa: E731
    h = filled(line, [0.0, 0.01])
    r = h.evaluate(0.004)
    assert r.n_used == 2
    np.testing.assert_allclose(r.p, [0.008, 0.996], atol=1e-12)
    np.testing.assert_allclose(r.dp, [2.0, -1.0], atol=1e-9)
    one = filled(line, [0.5])
    r1 = one.evaluate(0.5)
    assert r1.valid and r1.n_used == 1
    np.testing.assert_array_equal(r1.p, [1.0, 0.5])
    np.testing.assert_array_equal(r1.dp, [0.0, 0.0])


def test_empty_history_is_invalid_and_stale():
    r = ReferenceHistory(OPTS).evaluate(3.0)
    assert not r.valid and r.stale and r.stale_for_s == math.inf and r.n_used == 0
    np.testing.assert_array_equal(r.p, [0.0, 0.0])


# ------------------------------------------------------------------------------ history rules
def test_out_of_order_insertion_counts_reordered_and_matches_sorted():
    rng = np.random.default_rng(2)
    smp = samples(circle, np.arange(0, 200) * DT)
    arrival = list(smp)
    for k in range(0, 190, 7):  # swap neighbours: late by one or two samples
        j = k + int(rng.integers(1, 3))
        arrival[k], arrival[j] = arrival[j], arrival[k]
    ref = ReferenceHistory(OPTS)
    for s in smp:
        ref.insert(s)
    h = ReferenceHistory(OPTS)
    outcomes = [h.insert(s) for s in arrival]
    n_re = sum(o is InsertOutcome.REORDERED for o in outcomes)
    assert n_re > 0
    assert h.counters["reordered"] == n_re
    assert h.counters["accepted"] == 200 - n_re
    for tq in (0.05, 0.5, 1.234, 1.99, 2.5):
        assert same(h.evaluate(tq), ref.evaluate(tq))


def test_duplicates_are_rejected_and_change_nothing():
    h = filled(circle, np.arange(0, 100) * DT)
    before = [h.evaluate(tq) for tq in (0.3, 0.7, 0.99)]
    assert h.insert(PositionSample(10, 5.0, 5.0, 9.0, 9.0)) is InsertOutcome.DUPLICATE  # seq
    assert h.insert(PositionSample(999, 0.42, 0.5, 9.0, 9.0)) is InsertOutcome.DUPLICATE  # time
    assert h.insert(PositionSample(998, 0.99, 1.0, 9.0, 9.0)) is InsertOutcome.DUPLICATE  # newest
    assert h.counters["duplicate"] == 3
    assert len(h) == 100
    after = [h.evaluate(tq) for tq in (0.3, 0.7, 0.99)]
    assert all(same(a, b) for a, b in zip(before, after, strict=True))


@pytest.mark.parametrize(
    "bad",
    [
        PositionSample(500, math.nan, 0.5, 1.0, 1.0),
        PositionSample(500, 0.455, 0.5, math.nan, 1.0),
        PositionSample(500, 0.455, 0.5, 1.0, math.inf),
        PositionSample(500, 0.455, math.nan, 1.0, 1.0),
        PositionSample(500, math.inf, 0.5, 1.0, 1.0),
        PositionSample(500.0, 0.455, 0.5, 1.0, 1.0),  # type: ignore[arg-type]
        PositionSample(True, 0.455, 0.5, 1.0, 1.0),
        PositionSample(500, "0.455", 0.5, 1.0, 1.0),  # type: ignore[arg-type]
    ],
)
def test_non_finite_or_mistyped_samples_are_invalid(bad):
    h = filled(circle, np.arange(0, 100) * DT)
    before = [h.evaluate(tq) for tq in (0.45, 0.9, 1.5)]
    assert h.insert(bad) is InsertOutcome.INVALID
    assert h.counters["invalid"] == 1 and len(h) == 100 and h.t_newest_s == 0.99
    after = [h.evaluate(tq) for tq in (0.45, 0.9, 1.5)]
    assert all(same(a, b) for a, b in zip(before, after, strict=True))


def test_insert_rejects_a_non_sample():
    with pytest.raises(TypeError):
        ReferenceHistory(OPTS).insert((0, 0.0, 0.0, 1.0, 1.0))  # type: ignore[arg-type]


def test_bounded_history_evicts_the_oldest_and_rejects_too_old():
    opts = replace(OPTS, capacity=20)
    times = [t for t in np.arange(0, 30) * DT if abs(t - 0.25) > 1e-9]  # sample 25 missing
    h = ReferenceHistory(opts)
    for s in samples(cubic, times):
        h.insert(s)
    assert len(h) == 20 and h.counters["full_evicted"] == 9
    assert h.t_oldest_s == pytest.approx(0.09)
    before = h.evaluate(0.2)
    late = PositionSample(1000, 0.05, 0.4, 9.0, 9.0)
    assert h.insert(late) is InsertOutcome.TOO_OLD
    assert h.counters["too_old"] == 1 and len(h) == 20 and same(before, h.evaluate(0.2))
    p, _ = cubic(0.25)
    missing = PositionSample(1001, 0.25, 0.4, float(p[0]), float(p[1]))
    assert h.insert(missing) is InsertOutcome.REORDERED
    assert len(h) == 20 and h.t_oldest_s == pytest.approx(0.10)
    assert h.counters["full_evicted"] == 10
    # many more in-order samples: the buffer compacts and keeps working
    for s in samples(cubic, np.arange(30, 400) * DT, seq0=2000):
        assert h.insert(s) is InsertOutcome.ACCEPTED
    assert len(h) == 20 and h.t_oldest_s == pytest.approx(3.80)
    r = h.evaluate(3.9)
    p, dp = cubic(3.9)
    assert np.max(np.abs(r.p - p)) < 1e-9 and np.max(np.abs(r.dp - dp)) < 1e-9


# ---------------------------------------------------------------------------------- staleness
def quadratic(t: float) -> tuple[np.ndarray, np.ndarray]:
    p = np.array([3.0 - t + 0.8 * t**2, 0.5 * t - 0.25 * t**2])
    return p, np.array([-1.0 + 1.6 * t, 0.5 - 0.5 * t])


def test_stale_extrapolation_up_to_the_horizon_then_hold():
    assert EXTRAPOLATION_MAX_DEGREE >= 2  # a quadratic path extrapolates exactly
    h = filled(quadratic, np.arange(0, 101) * DT)  # newest at 1.00 s
    H = OPTS.max_extrapolation_s
    for tq in (1.0, 1.03, 1.07, 1.0 + H):
        r = h.evaluate(tq)
        p, dp = quadratic(tq)
        assert r.stale == (tq > 1.0)
        assert r.stale_for_s == pytest.approx(tq - 1.0, abs=1e-12)
        assert r.extrapolated_s == pytest.approx(tq - 1.0, abs=1e-12)
        assert np.max(np.abs(r.p - p)) < 1e-9 and np.max(np.abs(r.dp - dp)) < 1e-8
    horizon = h.evaluate(1.0 + H)
    for tq in (1.0 + H + 0.05, 1.7, 30.0):
        r = h.evaluate(tq)
        assert r.stale and r.valid
        assert r.stale_for_s == pytest.approx(tq - 1.0, abs=1e-12)
        assert r.extrapolated_s == pytest.approx(H, abs=1e-12)
        np.testing.assert_allclose(r.p, horizon.p, rtol=0, atol=1e-12)  # held at the horizon
        np.testing.assert_allclose(r.dp, horizon.dp, rtol=0, atol=1e-12)  # velocity kept
    for s in samples(quadratic, np.arange(101, 200) * DT, seq0=101):  # fresh samples return
        h.insert(s)
    r = h.evaluate(1.7)
    assert not r.stale and r.stale_for_s == 0.0 and r.extrapolated_s == 0.0
    np.testing.assert_allclose(r.p, quadratic(1.7)[0], atol=1e-9)


def test_query_before_the_oldest_sample_extrapolates_backwards_not_stale():
    h = filled(quadratic, np.arange(100, 200) * DT)
    r = h.evaluate(0.97)
    assert not r.stale and r.stale_for_s == 0.0
    assert r.extrapolated_s == pytest.approx(0.03)
    np.testing.assert_allclose(r.p, quadratic(0.97)[0], atol=1e-9)
    assert h.evaluate(0.2).extrapolated_s == pytest.approx(OPTS.max_extrapolation_s)


def test_evaluate_rejects_non_finite_query():
    h = filled(cubic, [0.0, 0.01])
    with pytest.raises(ValueError):
        h.evaluate(math.nan)


@pytest.mark.parametrize(
    "bad",
    [
        {"half_window_s": 0.0},
        {"half_window_s": math.nan},
        {"degree": -1},
        {"degree": 6},
        {"degree": 2.0},
        {"capacity": 0},
        {"max_extrapolation_s": -0.1},
    ],
)
def test_options_are_validated(bad):
    with pytest.raises(ValueError):
        ReferenceHistory(replace(OPTS, **bad))


# ---------------------------------------------------------------------------------- property
@settings(max_examples=120, deadline=None, derandomize=True)
@given(
    st.data(),
    st.integers(min_value=1, max_value=120),  # number of distinct samples
    st.integers(min_value=16, max_value=80),  # capacity (the declared range starts at 16)
    st.integers(min_value=1, max_value=3),  # degree (the declared range starts at 1)
)
def test_any_arrival_order_with_duplicates_gives_the_sorted_result(data, n, cap, degree):
    ticks = data.draw(st.lists(st.integers(0, 400), min_size=n, max_size=n, unique=True))
    ticks.sort()
    smp = samples(circle, [k * 0.005 for k in ticks])
    dups = data.draw(st.lists(st.sampled_from(range(n)), max_size=15))
    arrival = data.draw(st.permutations(smp + [smp[i] for i in dups]))
    opts = replace(OPTS, capacity=cap, degree=degree)
    ref = ReferenceHistory(opts)
    for s in smp:
        ref.insert(s)
    h = ReferenceHistory(opts)
    outs = [h.insert(s) for s in arrival]
    assert all(o is not InsertOutcome.INVALID for o in outs)
    c = h.counters
    assert c["accepted"] + c["reordered"] - c["full_evicted"] == len(h) == min(cap, n)
    assert c["duplicate"] + c["too_old"] >= len(dups)
    assert h.t_oldest_s == ref.t_oldest_s and h.t_newest_s == ref.t_newest_s
    t0, t1 = smp[0].t_source_s, smp[-1].t_source_s
    queries = [t0 - 0.03, t0, 0.5 * (t0 + t1), t1, t1 + 0.02, t1 + 1.0]
    queries += data.draw(st.lists(st.floats(t0 - 0.2, t1 + 0.2), min_size=1, max_size=4))
    for tq in queries:
        assert same(h.evaluate(tq), ref.evaluate(tq))


# ------------------------------------------------------------------------------ incarnations
def test_a_restarted_publisher_is_accepted_and_its_old_history_handled():
    # Incarnation 1 publishes 0..2 s (seq 0..200) and dies; incarnation 2 restarts at 2.5 s with
    # seq 0 again. Before, its samples were rejected as duplicates while the old ones were kept.
    h = ReferenceHistory(OPTS)
    old = [replace(s, incarnation=1) for s in samples(circle, np.arange(0, 201) * DT)]
    for s in old:
        assert h.insert(s) is InsertOutcome.ACCEPTED
    new_times = 2.5 + np.arange(0, 101) * DT
    new = [replace(s, incarnation=2) for s in samples(circle, new_times)]
    assert new[0].seq == old[0].seq == 0
    for s in new:
        assert h.insert(s) is InsertOutcome.ACCEPTED
    assert h.counters["duplicate"] == 0 and len(h) == len(old) + len(new)
    # The two incarnations are never fitted together: a query between them is stale from the
    # old side (the gap is shorter than max_gap_s, so it would be bridged without the boundary).
    assert 2.5 - 2.0 < OPTS.max_gap_s
    r = h.evaluate(2.3)
    assert r.stale and math.isclose(r.stale_for_s, 2.3 - 2.0, abs_tol=1e-9)
    # Just after the restart: fresh, from the new incarnation only (exact on the circle's fit).
    r = h.evaluate(2.5)
    p, dp = circle(2.5)
    assert not r.stale and np.max(np.abs(r.p - p)) < 1e-6 and np.max(np.abs(r.dp - dp)) < 1e-4
    only_new = filled(circle, new_times)
    assert same(r, only_new.evaluate(2.5))
    # A late sample of the old incarnation is rejected, and the history is unchanged.
    late = replace(old[-1], seq=999, t_source_s=2.005)
    assert h.insert(late) is InsertOutcome.OLD_INCARNATION
    assert len(h) == len(old) + len(new) and same(h.evaluate(2.5), r)
    # Duplicates are judged per incarnation.
    assert h.insert(new[5]) is InsertOutcome.DUPLICATE


def test_a_new_incarnation_supersedes_old_samples_at_or_after_its_start():
    # A restarted process whose clock is behind the old one's newest samples: the old samples
    # at or after its first source time are dropped (counted), the older ones kept.
    h = ReferenceHistory(OPTS)
    for s in samples(cubic, np.arange(0, 201) * DT):
        assert h.insert(replace(s, incarnation=5)).accepted
    first = replace(samples(cubic, [1.5])[0], incarnation=6, seq=0)
    assert h.insert(first) is InsertOutcome.ACCEPTED
    assert h.counters["superseded"] == 51  # 1.50 .. 2.00
    assert h.t_newest_s == 1.5 and len(h) == 150 + 1
    r = h.evaluate(1.495)
    assert r.stale  # between the incarnations: stale from the old side
