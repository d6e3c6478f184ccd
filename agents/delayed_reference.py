"""The follower's delayed reference p_{k-1}(t - T), p'_{k-1}(t - T), from timestamped samples.

Eq. (22)-(25) need the predecessor's position and velocity T seconds ago. The predecessor does
not send its velocity: it publishes timestamped positions (100 Hz by default); the follower keeps
them in a :class:`ReferenceHistory` and, every control tick, :meth:`ReferenceHistory.evaluate`
fits a local least-squares polynomial around t_query = t - T (on the predecessor's source clock)
and returns its value and derivative there (equations.md, "the delayed reference"). Because the
follower already holds samples newer than t - T, the fit uses samples on both sides of t_query:
no phase lag.

Only this module owns the history's rules (ordering, duplicates, staleness, extrapolation).

Fit (fresh case, t_oldest <= t_query <= t_newest)
    Samples with |t - t_query| <= half_window_s, polynomial of degree ``degree`` (default cubic).
    Widening, in this order, so that a gap never leaves one side empty: (1) include the
    ``max(1, (degree + 1) // 2)`` nearest samples on each side of t_query (left: t < t_query,
    right: t >= t_query) when the window holds fewer; (2) if still fewer than degree + 1 samples,
    add the next nearest samples alternately left and right; (3) if the whole history holds fewer,
    lower the degree to n_used - 1. A numerically rank-deficient fit also lowers the degree.
    Time is centred and scaled for conditioning: tau = (t - c) / s with c the midpoint and s the
    half span of the samples used (tau in [-1, 1]). Deviation from the brief's
    tau = (t - t_query) / half_window: a least-squares polynomial fit is invariant under an affine
    change of time, so the fitted function is the same; centring on the samples instead of on
    t_query makes the fit a function of the sample set alone, so it is computed once per set and
    reused by every 1 ms tick until the set changes (about every 10 ms).
    Solved by the normal equations (Hankel matrix of power sums, Cholesky) in plain Python
    (``agents.poly_fit``): for
    ~11 samples this is several times cheaper than numpy.linalg (see bench/bench_history.py).

Staleness (t_query > t_newest: no sample on the right side)
    stale = True, stale_for_s = t_query - t_newest, extrapolated_s = min(stale_for_s, H) with
    H = max_extrapolation_s. The fit uses the samples within 2 * half_window_s before t_newest (at
    least degree + 1 of them), with its degree capped at :data:`EXTRAPOLATION_MAX_DEGREE` (= 2):
    extrapolating a cubic amplifies sample noise far more than a quadratic does. The result is that
    polynomial at t_newest + extrapolated_s. Beyond the horizon the position is held at the
    horizon value and the velocity is kept at the fit's velocity there (not decayed): the follower
    owns the stale/rest policy (``stale_timeout_s``, ``rest_decel_mps2``) and needs a velocity
    direction to build M. This module only reports. Fresh samples clear the flag at once.
    The symmetric case t_query < t_oldest (history too short) extrapolates backwards the same way
    from the oldest samples, with stale = False, stale_for_s = 0 and extrapolated_s the backward
    distance (capped at H).

Gaps (``max_gap_s``)
    Two consecutive samples further apart than max_gap_s split the history into segments, and
    no fit crosses a segment boundary. A query inside such a gap is stale, evaluated exactly as
    if the samples after the gap had not arrived yet (stale_for_s = t_query - the sample before
    the gap), so a follower sees a long outage the same way in real time and in a replay, and
    never tracks a chord across it. A query at or after the first sample past the gap is fresh,
    fitted from that segment only. The widening rules above act within the segment.

Incarnations
    A sample carries the incarnation of its publisher (``bus.messages``: a restarted process
    publishes a larger one and starts its sequence numbers again). The history follows the
    newest incarnation seen. A sample of a newer incarnation starts a new segment: it is never
    fitted together with the older ones (a boundary, like a gap), every kept sample of older
    incarnations at or after its source time is dropped (counted as ``superseded``: the new
    process owns that time), and duplicates are judged per incarnation from then on (its seq 0
    is not the old seq 0). The older samples before it are kept, so a query between the two
    incarnations is stale from the old side, exactly as across a gap. A late sample of an older
    incarnation is rejected as ``OLD_INCARNATION`` (history unchanged).

History
    Bounded at ``capacity`` samples (the oldest is evicted), sorted by source time in Python lists
    with a moving start offset (amortised O(1) append, O(1) eviction, bisect look-ups; list bisect
    is ~10x cheaper per call than numpy.searchsorted here). Out-of-order samples are inserted in
    place. Samples with a non-finite field or a non-int seq are INVALID; a seq already kept or a
    source time already kept is a DUPLICATE; a sample older than the oldest kept one while the
    history is full is TOO_OLD (keeping it would evict it at once). In every rejected case the
    history is unchanged. The kept set is always the ``capacity`` newest distinct samples seen, so
    the result does not depend on arrival order.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from dataclasses import dataclass
from enum import Enum

import numpy as np

from agents.config import MAX_FIT_DEGREE, ReconstructionOptions
from agents.poly_fit import Fit, fit_samples, poly_accel, poly_eval

EXTRAPOLATION_MAX_DEGREE = 2  # degree cap of the fit used past the newest (or oldest) sample
MAX_DEGREE = MAX_FIT_DEGREE  # declared in agents.config (conditioning of the fit)


@dataclass(frozen=True, slots=True)
class PositionSample:
    """One published position of the predecessor.

    Attributes
    ----------
    seq : int
        Publisher's sequence number (unique per sample).
    t_source_s : float
        Time the position was measured, s, on the predecessor's (source) clock.
    t_receive_s : float
        Time the sample entered the follower's history, s, on the follower's clock (informational).
    x_m, y_m : float
        Measured position, m.
    incarnation : int
        Run of the publishing process (larger: newer; 0 when unknown).
    """

    seq: int
    t_source_s: float
    t_receive_s: float
    x_m: float
    y_m: float
    incarnation: int = 0


@dataclass(frozen=True, slots=True)
class DelayedReference:
    """The reconstructed delayed reference at one query time.

    Attributes
    ----------
    t_query_s : float
        Query time t - T, s, on the predecessor's clock.
    p : np.ndarray, shape (2,)
        Position p_{k-1}(t_query), m.
    dp : np.ndarray, shape (2,)
        Velocity p'_{k-1}(t_query), m/s.
    stale : bool
        True when no sample is at or after t_query (the result is extrapolated or held), and when
        the history is empty.
    stale_for_s : float
        t_query - t_newest, s, when stale (0.0 otherwise; inf when the history is empty).
    extrapolated_s : float
        How far past the samples the fit was evaluated, s: min(stale_for_s, max_extrapolation_s)
        when stale; the backward distance (capped) when t_query precedes the oldest sample;
        0.0 otherwise.
    n_used : int
        Number of samples in the fit.
    valid : bool
        False only when the history holds no sample at all (then p = dp = 0).
    """

    t_query_s: float
    p: np.ndarray
    dp: np.ndarray
    stale: bool
    stale_for_s: float
    extrapolated_s: float
    n_used: int
    valid: bool


class InsertOutcome(Enum):
    """Fate of a sample given to :meth:`ReferenceHistory.insert` (values are the counter keys).

    ``insert`` returns one of ACCEPTED (newest so far, appended), REORDERED (older than the newest,
    inserted in place), DUPLICATE, TOO_OLD, INVALID or OLD_INCARNATION. FULL_EVICTED and
    SUPERSEDED are never returned: they count kept samples later dropped (oldest first) to make
    room for a new one, and kept samples of an older incarnation dropped at an incarnation
    switch.
    """

    ACCEPTED = "accepted"
    REORDERED = "reordered"
    DUPLICATE = "duplicate"
    TOO_OLD = "too_old"
    INVALID = "invalid"
    OLD_INCARNATION = "old_incarnation"
    FULL_EVICTED = "full_evicted"
    SUPERSEDED = "superseded"

    @property
    def accepted(self) -> bool:
        """True when the sample entered the history."""
        return self is InsertOutcome.ACCEPTED or self is InsertOutcome.REORDERED


class ReferenceHistory:
    """Bounded, sorted history of the predecessor's samples and the delayed-reference fit.

    Parameters
    ----------
    options : ReconstructionOptions
        half_window_s (s, > 0), degree (0..5), capacity (samples, >= 1),
        max_extrapolation_s (s, >= 0). stale_timeout_s is the follower's, not used here.
    """

    def __init__(self, options: ReconstructionOptions) -> None:
        h = options.half_window_s
        if not (isinstance(h, int | float) and math.isfinite(h) and h > 0.0):
            raise ValueError(f"ReferenceHistory: half_window_s must be finite and > 0, got {h!r}")
        d = options.degree
        if not (isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_DEGREE):
            raise ValueError(
                f"ReferenceHistory: degree must be an int in 0..{MAX_DEGREE}, got {d!r}"
            )
        cap = options.capacity
        if not (isinstance(cap, int) and not isinstance(cap, bool) and cap >= 1):
            raise ValueError(f"ReferenceHistory: capacity must be an int >= 1, got {cap!r}")
        H = options.max_extrapolation_s
        if not (isinstance(H, int | float) and math.isfinite(H) and H >= 0.0):
            raise ValueError(
                f"ReferenceHistory: max_extrapolation_s must be finite and >= 0, got {H!r}"
            )
        G = options.max_gap_s
        if not (isinstance(G, int | float) and math.isfinite(G) and G > 0.0):
            raise ValueError(f"ReferenceHistory: max_gap_s must be finite and > 0, got {G!r}")
        self.options = options
        self._gap = float(G)
        self._h = float(h)
        self._deg = d
        self._cap = cap
        self._H = float(H)
        self._side = max(1, (d + 1) // 2)
        # Live samples are list[self._start:]; the dead prefix is dropped in bulk (amortised O(1)).
        self._start = 0
        self._t: list[float] = []
        self._x: list[float] = []
        self._y: list[float] = []
        self._seq: list[tuple[int, int]] = []  # (incarnation, seq) per sample
        self._seqs: set[tuple[int, int]] = set()
        self._counts: dict[str, int] = {o.value: 0 for o in InsertOutcome}
        self._inc: int | None = None  # incarnation followed (the newest seen)
        self._bounds: list[float] = []  # first source time of each newer incarnation (sorted)
        self._cache_key: tuple[float, float, int, int] | None = None
        self._cache_fit: Fit | None = None

    # ----------------------------------------------------------------------------- inspection
    def __len__(self) -> int:
        return len(self._t) - self._start

    @property
    def capacity(self) -> int:
        """Maximum number of samples kept."""
        return self._cap

    @property
    def t_newest_s(self) -> float | None:
        """Source time of the newest kept sample, s (None when empty)."""
        return self._t[-1] if len(self._t) > self._start else None

    @property
    def t_oldest_s(self) -> float | None:
        """Source time of the oldest kept sample, s (None when empty)."""
        return self._t[self._start] if len(self._t) > self._start else None

    @property
    def counters(self) -> dict[str, int]:
        """Insert outcomes so far, keyed by :class:`InsertOutcome` value (a copy)."""
        return dict(self._counts)

    # ---------------------------------------------------------------------------------- insert
    def _count(self, outcome: InsertOutcome) -> InsertOutcome:
        self._counts[outcome.value] += 1
        return outcome

    def _evict_oldest(self) -> None:
        self._seqs.discard(self._seq[self._start])
        self._start += 1
        self._counts[InsertOutcome.FULL_EVICTED.value] += 1
        if self._start >= self._cap:
            s = self._start
            del self._t[:s], self._x[:s], self._y[:s], self._seq[:s]
            self._start = 0

    def insert(self, sample: PositionSample) -> InsertOutcome:
        """Add one sample; return (and count) what happened to it. Never corrupts the history.

        Parameters
        ----------
        sample : PositionSample

        Returns
        -------
        InsertOutcome
            ACCEPTED, REORDERED, DUPLICATE, TOO_OLD or INVALID (see the class docstring).
        """
        if not isinstance(sample, PositionSample):
            raise TypeError(f"insert: expected PositionSample, got {type(sample).__name__}")
        seq = sample.seq
        t = sample.t_source_s
        x = sample.x_m
        y = sample.y_m
        try:
            ok = (type(seq) is int and math.isfinite(t) and math.isfinite(x)
                  and math.isfinite(y) and math.isfinite(sample.t_receive_s))
        except TypeError:
            ok = False
        inc = sample.incarnation
        if not ok or type(inc) is not int:
            return self._count(InsertOutcome.INVALID)
        t = float(t)
        if inc != self._inc:
            if self._inc is not None and inc < self._inc:
                return self._count(InsertOutcome.OLD_INCARNATION)
            self._switch_incarnation(inc, t)
        key = (inc, seq)  # duplicates are judged per incarnation
        if key in self._seqs:
            return self._count(InsertOutcome.DUPLICATE)
        ts = self._t
        start = self._start
        end = len(ts)
        if end == start or t > ts[-1]:  # in order: the common case, O(1) amortised
            if end - start >= self._cap:
                self._evict_oldest()
            ts.append(t)
            self._x.append(float(x))
            self._y.append(float(y))
            self._seq.append(key)
            self._seqs.add(key)
            return self._count(InsertOutcome.ACCEPTED)
        if end - start >= self._cap and t < ts[start]:
            return self._count(InsertOutcome.TOO_OLD)
        pos = bisect_left(ts, t, start, end)
        if ts[pos] == t:
            return self._count(InsertOutcome.DUPLICATE)
        if end - start >= self._cap:  # pos > start here, so it stays valid (or shifts by the cut)
            before = self._start
            self._evict_oldest()
            if self._start == 0 and before != 0:  # the dead prefix was just dropped
                pos -= before + 1
        self._t.insert(pos, t)
        self._x.insert(pos, float(x))
        self._y.insert(pos, float(y))
        self._seq.insert(pos, key)
        self._seqs.add(key)
        return self._count(InsertOutcome.REORDERED)

    def _switch_incarnation(self, inc: int, t: float) -> None:
        """Follow incarnation ``inc`` whose first sample here has source time t (docstring)."""
        first = self._inc is None
        self._inc = inc
        if first:
            return
        ts = self._t
        start = self._start
        cut = bisect_left(ts, t, start, len(ts))
        n_drop = len(ts) - cut
        if n_drop:
            self._seqs.difference_update(self._seq[cut:])
            del ts[cut:], self._x[cut:], self._y[cut:], self._seq[cut:]
            self._counts[InsertOutcome.SUPERSEDED.value] += n_drop
        self._bounds = [b for b in self._bounds if b < t]
        if len(ts) > start:
            self._bounds.append(t)
        self._cache_key = None

    def _split(self, j: int) -> bool:
        """True when samples j - 1 and j must not be fitted together (a gap or a boundary)."""
        ts = self._t
        if ts[j] - ts[j - 1] > self._gap:
            return True
        b = self._bounds
        if b:
            k = bisect_left(b, ts[j])
            return k < len(b) and b[k] == ts[j]
        return False

    def _crosses(self, i0: int, i1: int) -> bool:
        """True when samples i0..i1-1 may hold a split (cheap test; exact scan follows)."""
        ts = self._t
        if ts[i1 - 1] - ts[i0] > self._gap:
            return True
        b = self._bounds
        if b:
            k = bisect_right(b, ts[i0])
            return k < len(b) and b[k] <= ts[i1 - 1]
        return False

    # -------------------------------------------------------------------------------- evaluate
    def _fit_cached(self, i0: int, i1: int, deg: int) -> Fit:
        ts = self._t
        key = (ts[i0], ts[i1 - 1], i1 - i0, deg)
        if key != self._cache_key:
            # Samples are immutable and only the oldest is ever removed, so between two calls the
            # samples within [first, last] can only grow: (first, last, count) names the set.
            self._cache_fit = fit_samples(ts, self._x, self._y, i0, i1, deg, self._h)
            self._cache_key = key
        return self._cache_fit  # type: ignore[return-value]  # None only when nothing was fitted

    def _edge_window(self, newest: bool, i_end: int | None = None) -> tuple[int, int, int]:
        """Index range and degree of the extrapolation fit at the newest (or oldest) end.

        ``i_end`` (newest only): treat the samples before this index as the whole history (the
        left side of a gap). The range never crosses a gap (``max_gap_s``).
        """
        ts = self._t
        start = self._start
        end = len(ts) if i_end is None else i_end
        deg = min(self._deg, EXTRAPOLATION_MAX_DEGREE)
        if newest:
            i1 = end
            i0 = bisect_left(ts, ts[i1 - 1] - 2.0 * self._h, start, i1)
            i0 = max(start, min(i0, i1 - (deg + 1)))
            if self._crosses(i0, i1):
                for j in range(i1 - 1, i0, -1):
                    if self._split(j):
                        i0 = j
                        break
        else:
            i0 = start
            i1 = bisect_right(ts, ts[start] + 2.0 * self._h, start, end)
            i1 = min(end, max(i1, i0 + deg + 1))
            if self._crosses(i0, i1):
                for j in range(i0 + 1, i1):
                    if self._split(j):
                        i1 = j
                        break
        return i0, i1, deg

    def _segment_window(self, lo: int, hi: int, mid: int, deg: int) -> tuple[int, int]:
        """[lo, hi) cut to the segment holding sample ``mid`` (no gap > max_gap_s inside), then
        widened within that segment to deg + 1 samples where it has them."""
        ts = self._t
        for j in range(mid, lo, -1):
            if self._split(j):
                lo = j
                break
        for j in range(mid + 1, hi):
            if self._split(j):
                hi = j
                break
        start, end = self._start, len(ts)
        while hi - lo < deg + 1:
            if hi < end and not self._split(hi):
                hi += 1
            elif lo > start and not self._split(lo):
                lo -= 1
            else:
                break
        return lo, hi

    def _stale_at(self, tq: float, i_end: int) -> DelayedReference:
        """Stale result for tq past the sample i_end - 1 (the newest, or the left of a gap)."""
        t_new = self._t[i_end - 1]
        stale_for = tq - t_new
        ext = min(stale_for, self._H)
        i0, i1, deg = self._edge_window(True, i_end)
        px, py, dx, dy = poly_eval(self._fit_cached(i0, i1, deg), t_new + ext)
        return DelayedReference(tq, np.array((px, py)), np.array((dx, dy)), True, stale_for,
                                ext, i1 - i0, True)

    def evaluate(self, t_query_s: float) -> DelayedReference:
        """Predecessor's position and velocity at t_query_s = t - T (its source clock).

        Parameters
        ----------
        t_query_s : float
            Query time, s.

        Returns
        -------
        DelayedReference
            See the module docstring for the fit, the widening and the staleness rules.
        """
        tq = float(t_query_s)
        if not math.isfinite(tq):
            raise ValueError(f"evaluate: t_query_s must be finite, got {t_query_s!r}")
        ts = self._t
        start = self._start
        end = len(ts)
        if end == start:
            return DelayedReference(tq, np.zeros(2), np.zeros(2), True, math.inf, 0.0, 0, False)
        t_new = ts[-1]
        t_old = ts[start]
        if tq > t_new:
            return self._stale_at(tq, end)
        if tq < t_old:
            ext = min(t_old - tq, self._H)
            i0, i1, deg = self._edge_window(newest=False)
            px, py, dx, dy = poly_eval(self._fit_cached(i0, i1, deg), t_old - ext)
            return DelayedReference(tq, np.array((px, py)), np.array((dx, dy)), False, 0.0,
                                    ext, i1 - i0, True)
        h = self._h
        deg = self._deg
        m = self._side
        mid = bisect_left(ts, tq, start, end)  # first sample with t >= tq: the right side
        if mid > start and tq < ts[mid] and self._split(mid):
            return self._stale_at(tq, mid)  # inside a gap: as if nothing after it had come yet
        lo = min(bisect_left(ts, tq - h, start, mid), max(start, mid - m))
        hi = max(bisect_right(ts, tq + h, mid, end), min(end, mid + m))
        while hi - lo < deg + 1 and (lo > start or hi < end):
            if lo > start:
                lo -= 1
            if hi - lo < deg + 1 and hi < end:
                hi += 1
        if self._crosses(lo, hi):  # the window may cross a gap: keep tq's segment only
            lo, hi = self._segment_window(lo, hi, mid, deg)
        px, py, dx, dy = poly_eval(self._fit_cached(lo, hi, deg), tq)
        return DelayedReference(tq, np.array((px, py)), np.array((dx, dy)), False, 0.0, 0.0,
                                hi - lo, True)

    def acceleration_at(self, t_s: float) -> tuple[float, float]:
        """Second derivative p''_{k-1} (m/s^2) of the fit the last :meth:`evaluate` used, at t_s.

        Call it right after ``evaluate(t_s)`` with the same time (the fit is the cached one, so
        this costs a few multiplications); (0, 0) when no fit has been made yet. The follower's
        optional acceleration feed-forward (``FollowerOptions.feedforward``) uses it only on
        interior (not stale, not extrapolated) evaluations.
        """
        fit = self._cache_fit
        if fit is None:
            return 0.0, 0.0
        return poly_accel(fit, float(t_s))
