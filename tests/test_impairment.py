"""bus.impairment: statistics match the configuration, reproducibility, validation, ReleaseQueue.

Tolerances are fixed in advance from sampling theory (5 standard errors, or 99.99 % binomial
confidence intervals); every run is seeded, so the outcome is deterministic.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy import stats

from bus.impairment import (
    IDEAL,
    ImpairmentConfig,
    LinkImpairment,
    ReleaseQueue,
)

N = 4000
Z = 5.0  # standard errors allowed


def _run(cfg: ImpairmentConfig, seed: int = 1, n: int = N, period_s: float = 0.01):
    link = LinkImpairment(cfg, seed)
    out = [link.decide(i * period_s, i) for i in range(n)]
    return link, out


def _binom_ci(k: int, n: int) -> tuple[float, float]:
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.9999, method="exact")
    return ci.low, ci.high


# ----------------------------------------------------------------------------- ideal


def test_ideal_is_valid_and_delivers_once_with_zero_delay():
    assert IDEAL.is_ideal
    assert ImpairmentConfig.model_validate({}) == IDEAL
    link, out = _run(IDEAL, n=100)
    assert all(d == [0.0] for d in out)
    c = link.columns()
    assert c["seq"].tolist() == list(range(100))
    assert not c["dropped"].any() and not c["duplicate"].any()
    assert np.all(c["delay_s"] == 0.0)


def test_non_ideal_is_detected():
    assert not ImpairmentConfig(delay_s=0.01).is_ideal
    assert not ImpairmentConfig(outages=[(1.0, 2.0)]).is_ideal
    assert not ImpairmentConfig(duplicate_p=0.1).is_ideal


def test_fixed_delay_only():
    link, out = _run(ImpairmentConfig(delay_s=0.2), n=50)
    assert all(d == [0.2] for d in out)


# ----------------------------------------------------------------------------- jitter

_JITTERS = [
    ({"kind": "uniform", "low_s": 0.002, "high_s": 0.012}, stats.uniform(loc=0.002, scale=0.01)),
    (
        {"kind": "normal", "std_s": 0.005, "mean_s": 0.001},
        stats.truncnorm(a=-0.001 / 0.005, b=np.inf, loc=0.001, scale=0.005),
    ),
    ({"kind": "normal", "std_s": 0.003}, stats.halfnorm(scale=0.003)),
    ({"kind": "exponential", "mean_s": 0.004}, stats.expon(scale=0.004)),
    ({"kind": "pareto", "scale_s": 0.002, "alpha": 4.5}, stats.lomax(c=4.5, scale=0.002)),
]


@pytest.mark.parametrize(("jitter", "dist"), _JITTERS, ids=lambda v: getattr(v, "get", str)("kind"))
def test_jitter_mean_and_percentiles_match(jitter, dist):
    delay = 0.05
    _, out = _run(ImpairmentConfig(delay_s=delay, jitter=jitter), seed=7)
    d = np.array([x[0] for x in out])
    assert d.size == N
    assert d.min() >= delay
    j = d - delay
    assert abs(j.mean() - dist.mean()) <= Z * dist.std() / math.sqrt(N)
    for q in (0.1, 0.5, 0.9, 0.99):
        frac = np.mean(j <= dist.ppf(q))
        assert abs(frac - q) <= Z * math.sqrt(q * (1 - q) / N), q
    assert stats.kstest(j, dist.cdf).pvalue > 1e-4


def test_heavy_pareto_tail_percentiles():
    # alpha = 1.5: finite mean, infinite variance; check the tail through the empirical CDF.
    dist = stats.lomax(c=1.5, scale=0.001)
    _, out = _run(ImpairmentConfig(jitter={"kind": "pareto", "scale_s": 0.001, "alpha": 1.5}))
    j = np.array([x[0] for x in out])
    for q in (0.5, 0.9, 0.99, 0.999):
        frac = np.mean(j <= dist.ppf(q))
        assert abs(frac - q) <= Z * math.sqrt(q * (1 - q) / N), q
    assert j.max() > 10 * np.median(j)  # a heavy tail is there


def test_truncated_normal_has_no_point_mass_at_zero():
    _, out = _run(ImpairmentConfig(jitter={"kind": "normal", "std_s": 0.01}))
    j = np.array([x[0] for x in out])
    assert j.min() >= 0.0
    assert np.count_nonzero(j == 0.0) == 0


# ----------------------------------------------------------------------------- loss


def test_bernoulli_loss_rate_within_binomial_ci():
    p = 0.1
    link, out = _run(ImpairmentConfig(loss={"kind": "bernoulli", "p": p}), n=5000)
    lost = sum(1 for d in out if not d)
    lo, hi = _binom_ci(lost, 5000)
    assert lo <= p <= hi
    s = link.summary()
    assert s.dropped == lost and s.dropped_by_reason == {"bernoulli": lost, "burst": 0, "outage": 0}
    assert s.loss_rate == pytest.approx(lost / 5000)


def test_gilbert_elliott_burst_length_and_stationary_rate():
    p_gb, p_bg, n = 0.02, 0.25, 20000
    cfg = ImpairmentConfig(loss={"kind": "gilbert_elliott", "p_good_to_bad": p_gb,
                                 "p_bad_to_good": p_bg, "loss_in_good": 0.0, "loss_in_bad": 1.0})
    link, out = _run(cfg, seed=3, n=n)
    c = link.columns()
    s = link.summary()
    # Every loss is a burst loss, in the bad state, and only there.
    assert np.array_equal(c["dropped"], c["ge_bad"])
    assert s.dropped_by_reason["burst"] == s.dropped and s.dropped_by_reason["bernoulli"] == 0
    assert np.array_equal(s.loss_runs, s.bad_runs)
    # Stay in the bad state: geometric, mean 1 / p_bg.
    runs = s.bad_runs
    mean_expected = 1.0 / p_bg
    sd = math.sqrt(1.0 - p_bg) / p_bg
    assert abs(runs.mean() - mean_expected) <= Z * sd / math.sqrt(runs.size)
    # Stationary loss rate, with the Markov chain's variance of the mean.
    pi_b = p_gb / (p_gb + p_bg)
    lam = 1.0 - p_gb - p_bg
    se = math.sqrt(pi_b * (1 - pi_b) * (1 + lam) / (1 - lam) / n)
    assert abs(s.loss_rate - pi_b) <= Z * se
    # Transition frequencies.
    bad = c["ge_bad"]
    from_bad = bad[:-1]
    k = int(np.count_nonzero(from_bad & ~bad[1:]))
    lo, hi = _binom_ci(k, int(from_bad.sum()))
    assert lo <= p_bg <= hi


def test_gilbert_elliott_with_losses_in_both_states():
    p_gb, p_bg, lg, lb, n = 0.05, 0.3, 0.02, 0.6, 20000
    cfg = ImpairmentConfig(loss={"kind": "gilbert_elliott", "p_good_to_bad": p_gb,
                                 "p_bad_to_good": p_bg, "loss_in_good": lg, "loss_in_bad": lb})
    link, _ = _run(cfg, seed=11, n=n)
    c = link.columns()
    assert set(c["reason"][c["ge_bad"] & c["dropped"]]) == {"burst"}
    assert set(c["reason"][~c["ge_bad"] & c["dropped"]]) == {"bernoulli"}
    pi_b = p_gb / (p_gb + p_bg)
    expected = (1 - pi_b) * lg + pi_b * lb
    lam = 1.0 - p_gb - p_bg
    var = ((1 - pi_b) * lg * (1 - lg) + pi_b * lb * (1 - lb)
           + (lb - lg) ** 2 * pi_b * (1 - pi_b) * (1 + lam) / (1 - lam))
    assert abs(link.summary().loss_rate - expected) <= Z * math.sqrt(var / n)
    # Loss probability within each state.
    for state, p in ((True, lb), (False, lg)):
        sel = c["ge_bad"] == state
        lo, hi = _binom_ci(int(c["dropped"][sel].sum()), int(sel.sum()))
        assert lo <= p <= hi


# ----------------------------------------------------------------------------- duplication


def test_duplication_rate_and_independent_delay():
    p = 0.2
    cfg = ImpairmentConfig(delay_s=0.01, duplicate_p=p,
                           jitter={"kind": "uniform", "low_s": 0.0, "high_s": 0.01})
    link, out = _run(cfg, n=5000)
    dups = [d for d in out if len(d) == 2]
    assert all(len(d) in (1, 2) for d in out)
    lo, hi = _binom_ci(len(dups), 5000)
    assert lo <= p <= hi
    a = np.array([d[0] for d in dups])
    b = np.array([d[1] for d in dups])
    assert np.all(a != b)
    assert abs(np.corrcoef(a, b)[0, 1]) <= Z / math.sqrt(len(dups))
    assert link.summary().duplicates == len(dups)
    c = link.columns()
    assert np.array_equal(c["duplicate"], ~np.isnan(c["dup_delay_s"]))


def test_dropped_samples_are_never_duplicated():
    cfg = ImpairmentConfig(duplicate_p=0.5, loss={"kind": "bernoulli", "p": 0.5})
    link, out = _run(cfg, n=2000)
    c = link.columns()
    assert not (c["dropped"] & c["duplicate"]).any()
    assert all(len(d) in (0, 1, 2) for d in out)


# ----------------------------------------------------------------------------- outages


def test_outages_drop_everything_inside_and_nothing_else():
    jitter = {"kind": "uniform", "low_s": 0.0, "high_s": 0.005}
    windows = [(1.0, 2.0), (3.5, 3.6), (3.55, 3.8)]  # the last two overlap
    with_out = ImpairmentConfig(jitter=jitter, outages=windows)
    without = ImpairmentConfig(jitter=jitter)
    period, n = 0.001, 5000
    a, out_a = _run(with_out, seed=5, n=n, period_s=period)
    _, out_b = _run(without, seed=5, n=n, period_s=period)
    t = a.columns()["t_s"]
    inside = ((t >= 1.0) & (t < 2.0)) | ((t >= 3.5) & (t < 3.8))
    ca = a.columns()
    assert np.array_equal(ca["dropped"], inside)
    assert set(ca["reason"][inside]) == {"outage"}
    # Outside the windows the decisions are those of the same seed without outages.
    for i in np.flatnonzero(~inside):
        assert out_a[i] == out_b[i]
    assert a.summary().dropped_by_reason["outage"] == int(inside.sum())


def test_outage_window_is_half_open():
    link = LinkImpairment(ImpairmentConfig(outages=[(1.0, 2.0)]), 0)
    assert link.decide(0.999999) == [0.0]
    assert link.decide(1.0) == []
    assert link.decide(1.999999) == []
    assert link.decide(2.0) == [0.0]


# ----------------------------------------------------------------------------- reordering


def test_explicit_reorder_hold():
    p, hold = 0.05, 0.05
    link, out = _run(ImpairmentConfig(delay_s=0.01, reorder={"p": p, "delay_s": hold}), n=5000)
    c = link.columns()
    lo, hi = _binom_ci(int(c["held"].sum()), 5000)
    assert lo <= p <= hi
    assert np.allclose(c["delay_s"][c["held"]], 0.01 + hold)
    assert np.allclose(c["delay_s"][~c["held"]], 0.01)
    assert link.summary().reordered > 0


@pytest.mark.parametrize(("width_s", "reorders"), [(0.005, False), (0.03, True)])
def test_reordering_follows_from_jitter_wider_than_period(width_s, reorders):
    cfg = ImpairmentConfig(jitter={"kind": "uniform", "low_s": 0.0, "high_s": width_s})
    link, _ = _run(cfg, n=2000, period_s=0.01)
    assert (link.summary().reordered > 0) is reorders


# ----------------------------------------------------------------------------- reproducibility

_FULL = ImpairmentConfig(
    delay_s=0.02,
    jitter={"kind": "exponential", "mean_s": 0.003},
    loss={"kind": "gilbert_elliott", "p_good_to_bad": 0.01, "p_bad_to_good": 0.3,
          "loss_in_good": 0.01},
    duplicate_p=0.05,
    reorder={"p": 0.02, "delay_s": 0.04},
    outages=[(5.0, 6.0)],
)


def test_same_seed_same_sequence_different_seed_differs():
    _, a = _run(_FULL, seed=42, n=2000)
    _, b = _run(_FULL, seed=42, n=2000)
    _, c = _run(_FULL, seed=43, n=2000)
    assert a == b
    assert a != c
    la, lb = LinkImpairment(_FULL, 9), LinkImpairment(_FULL, 9)
    for i in range(500):
        la.decide(i * 0.01, i)
        lb.decide(i * 0.01, i)
    ca, cb = la.columns(), lb.columns()
    for k in ca:
        assert np.array_equal(ca[k], cb[k], equal_nan=ca[k].dtype.kind == "f"), k


def test_loss_does_not_shift_the_jitter_stream():
    jitter = {"kind": "normal", "std_s": 0.004}
    _, lossy = _run(ImpairmentConfig(jitter=jitter, loss={"kind": "bernoulli", "p": 0.3}), seed=2)
    _, clean = _run(ImpairmentConfig(jitter=jitter), seed=2)
    delivered = [i for i, d in enumerate(lossy) if d]
    assert 0 < len(delivered) < N
    assert all(lossy[i] == clean[i] for i in delivered)


def test_seq_none_recorded_as_minus_one_and_summary_is_json():
    link = LinkImpairment(_FULL, 0)
    for i in range(300):
        link.decide(i * 0.01)
    assert np.all(link.columns()["seq"] == -1)
    assert len(link) == 300
    d = link.summary().as_dict()
    json.dumps(d)
    assert d["n"] == 300
    assert d["delivered"] + d["dropped"] == 300


def test_record_off_keeps_no_log():
    link = LinkImpairment(_FULL, 0, record=False)
    for i in range(100):
        link.decide(i * 0.01, i)
    assert len(link) == 0


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("data", "loc"),
    [
        ({"delay_s": -0.1}, ("delay_s",)),
        ({"delay_s": float("nan")}, ("delay_s",)),
        ({"dealy_s": 0.1}, ("dealy_s",)),
        ({"duplicate_p": 1.5}, ("duplicate_p",)),
        ({"jitter": {"kind": "uniform", "low_s": 0.2, "high_s": 0.1}}, ("jitter", "uniform")),
        ({"jitter": {"kind": "uniform", "low_s": -1.0, "high_s": 0.1}},
         ("jitter", "uniform", "low_s")),
        ({"jitter": {"kind": "normal", "std_s": 0.0}}, ("jitter", "normal", "std_s")),
        ({"jitter": {"kind": "normal", "std_s": 0.1, "mean_s": -0.1}},
         ("jitter", "normal", "mean_s")),
        ({"jitter": {"kind": "exponential", "mean_s": -1}}, ("jitter", "exponential", "mean_s")),
        ({"jitter": {"kind": "pareto", "scale_s": 0.01, "alpha": 1.0}},
         ("jitter", "pareto", "alpha")),
        ({"jitter": {"kind": "gamma"}}, ("jitter",)),
        ({"loss": {"kind": "bernoulli", "p": -0.1}}, ("loss", "bernoulli", "p")),
        ({"loss": {"kind": "bernoulli", "q": 0.1}}, ("loss", "bernoulli", "p")),
        ({"loss": {"kind": "gilbert_elliott", "p_good_to_bad": 0.1, "p_bad_to_good": 0.0}},
         ("loss", "gilbert_elliott", "p_bad_to_good")),
        ({"loss": {"kind": "gilbert_elliott", "p_good_to_bad": 0.1, "p_bad_to_good": 0.5,
                   "loss_in_bad": 2}}, ("loss", "gilbert_elliott", "loss_in_bad")),
        ({"reorder": {"p": 0.1, "delay_s": -1}}, ("reorder", "delay_s")),
        ({"outages": [[2.0, 1.0]]}, ("outages",)),
        ({"outages": [[1.0]]}, ("outages", 0)),
    ],
)
def test_bad_config_names_the_field(data, loc):
    with pytest.raises(ValidationError) as info:
        ImpairmentConfig.model_validate(data)
    locs = [tuple(e["loc"]) for e in info.value.errors()]
    assert any(x[: len(loc)] == loc for x in locs), locs


def test_config_is_frozen_and_round_trips():
    with pytest.raises(ValidationError):
        _FULL.delay_s = 1.0  # type: ignore[misc]
    assert ImpairmentConfig.model_validate(_FULL.model_dump()) == _FULL
    assert ImpairmentConfig.model_validate_json(_FULL.model_dump_json()) == _FULL


@pytest.mark.parametrize("seed", [-1, 1.5, True, "1"])
def test_bad_seed_raises_value_error(seed):
    with pytest.raises(ValueError, match="seed"):
        LinkImpairment(IDEAL, seed)  # type: ignore[arg-type]


def test_config_must_be_a_model():
    with pytest.raises(ValueError, match="ImpairmentConfig"):
        LinkImpairment({"delay_s": 0.1}, 0)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- ReleaseQueue


def test_release_queue_releases_in_order_never_early():
    rng = np.random.default_rng(0)
    q = ReleaseQueue()
    times = rng.uniform(0.0, 1.0, 500)
    for i, t in enumerate(times):
        q.push(float(t), i)
    assert len(q) == 500 and q.next_release_s() == pytest.approx(times.min())
    released: list[int] = []
    for now in np.arange(0.0, 1.05, 0.01):
        due = q.pop_due(float(now))
        assert all(times[i] <= now for i in due)
        released.extend(due)
    assert released == list(np.argsort(times, kind="stable"))
    assert len(q) == 0 and q.next_release_s() is None


def test_release_queue_ties_keep_push_order_and_rejects_nan():
    q = ReleaseQueue()
    for item in "abc":
        q.push(1.0, item)
    q.push(0.5, "z")
    assert q.pop_due(0.9) == ["z"]
    assert q.pop_due(1.0) == ["a", "b", "c"]
    with pytest.raises(ValueError):
        q.push(float("nan"), "x")


def test_impairment_with_release_queue_delivers_at_arrival_plus_delay():
    link = LinkImpairment(ImpairmentConfig(delay_s=0.02, duplicate_p=0.3), 4)
    q = ReleaseQueue()
    expected = []
    for i in range(200):
        t = i * 0.01
        for d in link.decide(t, i):
            q.push(t + d, (i, t + d))
            expected.append(t + d)
    got = []
    for k in range(0, 2100):
        now = k * 0.001
        for _, rel in q.pop_due(now):
            assert rel <= now + 1e-12
            got.append(rel)
    assert got == sorted(expected)
