"""Receive-side link impairment: delay, jitter, loss, duplication, reordering and outages.

One ``LinkImpairment`` stands between a publisher and one subscriber and is applied on the
receiving side: for every sample the bus hands over, ``decide(t_s, seq)`` returns the extra
delays (s) of the copies to deliver (``[]`` = dropped). The same object serves the one-process
harness (simulated time) and the real-time subscriber (with ``ReleaseQueue``).

Only this file owns the impairment model. Configuration is validated once by pydantic
(``ImpairmentConfig``); ``LinkImpairment`` copies it into plain attributes so a call costs a
few hundred nanoseconds (it runs at 1 kHz inside a control process).

Randomness and reproducibility
------------------------------
Each feature draws from its own stream derived from ``numpy.random.PCG64(seed)`` (jumped
0, 1, 2, 3 times: loss, jitter, reorder, duplication), in blocks. Every call consumes a fixed
number of draws from each enabled stream whatever the other features do (the jitter stream
gives two values per call: the original and a possible duplicate), so changing one feature
leaves the others' sequences unchanged, and outages only overlay drops on an unchanged
sequence. The same (config, seed, call sequence) always gives the same decisions.
"""

from __future__ import annotations

import bisect
import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = [
    "DROP_REASONS",
    "IDEAL",
    "BernoulliLoss",
    "GilbertElliottLoss",
    "ImpairmentConfig",
    "ImpairmentSummary",
    "JitterConfig",
    "LinkImpairment",
    "LossConfig",
    "NoJitter",
    "NoLoss",
    "NormalJitter",
    "ExponentialJitter",
    "ParetoJitter",
    "ReleaseQueue",
    "ReorderConfig",
    "UniformJitter",
]

DROP_REASONS: tuple[str, ...] = ("bernoulli", "burst", "outage")
"""Reasons recorded for a dropped sample ("" when delivered)."""

_BLOCK = 1024  # random draws fetched per refill of a stream


# --------------------------------------------------------------------------- configuration


class _Model(BaseModel):
    """Every impairment table: unknown keys, NaN and infinity rejected; frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class NoJitter(_Model):
    """No jitter: every copy is delayed by exactly ``delay_s``."""

    kind: Literal["none"] = "none"


class UniformJitter(_Model):
    """Jitter uniform on [``low_s``, ``high_s``] (s), added to the fixed delay."""

    kind: Literal["uniform"] = "uniform"
    low_s: float = Field(0.0, ge=0.0, description="lower bound of the jitter (s), >= 0")
    high_s: float = Field(..., ge=0.0, description="upper bound of the jitter (s), >= low_s")

    @model_validator(mode="after")
    def _ordered(self) -> UniformJitter:
        if self.high_s < self.low_s:
            raise ValueError(f"high_s ({self.high_s}) must be >= low_s ({self.low_s})")
        return self


class NormalJitter(_Model):
    """Jitter N(``mean_s``, ``std_s``^2) truncated to [0, inf) (s).

    Truncated (resampled), not clipped: there is no point mass at 0, and the total delay is
    never below ``delay_s``. ``mean_s`` = 0 gives a half-normal, mean ``std_s`` sqrt(2/pi).
    """

    kind: Literal["normal"] = "normal"
    std_s: float = Field(..., gt=0.0, description="standard deviation before truncation (s)")
    mean_s: float = Field(
        0.0, ge=0.0, description="mean before truncation (s), >= 0 (acceptance >= 1/2)"
    )


class ExponentialJitter(_Model):
    """Exponential jitter with mean ``mean_s`` (s)."""

    kind: Literal["exponential"] = "exponential"
    mean_s: float = Field(..., gt=0.0, description="mean of the jitter (s)")


class ParetoJitter(_Model):
    """Heavy-tailed jitter: Pareto type II (Lomax) with scale ``scale_s`` (s), shape ``alpha``.

    P(jitter > x) = (1 + x / scale_s)^(-alpha) for x >= 0; mean scale_s / (alpha - 1), which
    is why ``alpha`` > 1 is required; the variance is finite only for alpha > 2. Equivalently
    a classical Pareto with minimum ``scale_s``, shifted left by ``scale_s``.
    """

    kind: Literal["pareto"] = "pareto"
    scale_s: float = Field(..., gt=0.0, description="scale of the tail (s)")
    alpha: float = Field(..., gt=1.0, description="tail shape (dimensionless), > 1")


JitterConfig = Annotated[
    NoJitter | UniformJitter | NormalJitter | ExponentialJitter | ParetoJitter,
    Field(discriminator="kind"),
]


class NoLoss(_Model):
    """No random loss (outages still apply)."""

    kind: Literal["none"] = "none"


class BernoulliLoss(_Model):
    """Independent loss of each sample with probability ``p``. Drop reason ``"bernoulli"``."""

    kind: Literal["bernoulli"] = "bernoulli"
    p: float = Field(..., ge=0.0, le=1.0, description="loss probability per sample")


class GilbertElliottLoss(_Model):
    """Two-state Markov (Gilbert-Elliott) burst loss, stepped once per sample.

    Each sample is lost with probability ``loss_in_good`` or ``loss_in_bad`` according to the
    current state, then the state moves (good -> bad with ``p_good_to_bad``, bad -> good with
    ``p_bad_to_good``). The initial state is drawn from the stationary distribution
    pi_bad = p_good_to_bad / (p_good_to_bad + p_bad_to_good). Mean stay in the bad state:
    1 / p_bad_to_good samples; stationary loss rate
    pi_good * loss_in_good + pi_bad * loss_in_bad. Losses in the bad state are recorded as
    ``"burst"``, losses in the good state as ``"bernoulli"``.
    """

    kind: Literal["gilbert_elliott"] = "gilbert_elliott"
    p_good_to_bad: float = Field(..., ge=0.0, le=1.0, description="P(good -> bad) per sample")
    p_bad_to_good: float = Field(..., gt=0.0, le=1.0, description="P(bad -> good) per sample")
    loss_in_good: float = Field(0.0, ge=0.0, le=1.0, description="loss probability in good")
    loss_in_bad: float = Field(1.0, ge=0.0, le=1.0, description="loss probability in bad")


LossConfig = Annotated[
    NoLoss | BernoulliLoss | GilbertElliottLoss, Field(discriminator="kind")
]


class ReorderConfig(_Model):
    """Explicit reordering: with probability ``p`` a copy is held an extra ``delay_s`` (s).

    Samples published during the hold overtake it. Reordering also follows from jitter wider
    than the publish period, without this option.
    """

    p: float = Field(0.0, ge=0.0, le=1.0, description="probability a copy is held back")
    delay_s: float = Field(0.0, ge=0.0, description="extra hold of a held copy (s)")


class ImpairmentConfig(_Model):
    """Impairment of one link (publisher -> one subscriber), applied on the receiving side.

    The delay of a delivered copy is ``delay_s`` + jitter (+ ``reorder.delay_s`` when held).
    ``outages`` are [start_s, end_s) windows in run-clock seconds (of the call's ``t_s``)
    during which every sample is dropped. The default configuration is ``IDEAL``.
    """

    delay_s: float = Field(0.0, ge=0.0, description="fixed one-way delay (s)")
    jitter: JitterConfig = Field(default_factory=NoJitter, description="random extra delay")
    loss: LossConfig = Field(default_factory=NoLoss, description="random loss model")
    duplicate_p: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="probability a delivered sample gets a second copy (own delay draw)",
    )
    reorder: ReorderConfig = Field(default_factory=ReorderConfig, description="held copies")
    outages: tuple[tuple[float, float], ...] = Field(
        (), description="[start_s, end_s) windows, run-clock s, where everything is dropped"
    )

    @field_validator("outages")
    @classmethod
    def _windows(cls, v: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        for i, (start, end) in enumerate(v):
            if not end > start:
                raise ValueError(f"outage {i}: end_s ({end}) must be > start_s ({start})")
        return v

    @property
    def is_ideal(self) -> bool:
        """True when no feature is active: ``decide`` always returns ``[0.0]``."""
        return (
            self.delay_s == 0.0
            and self.jitter.kind == "none"
            and self.loss.kind == "none"
            and self.duplicate_p == 0.0
            and self.reorder.p == 0.0
            and not self.outages
        )


IDEAL = ImpairmentConfig()
"""No impairment: every sample delivered once with zero delay."""


# --------------------------------------------------------------------------- the link


class _Stream:
    """Floats from a generator, fetched ``_BLOCK`` at a time (cheap scalar draws)."""

    __slots__ = ("_draw", "_buf", "_i")

    def __init__(self, draw: Callable[[], np.ndarray]) -> None:
        self._draw = draw
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        i = self._i
        if i >= len(self._buf):
            self._buf = []
            while not self._buf:  # a truncated block may (in theory) come back empty
                self._buf = self._draw().tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]


def _jitter_draw(cfg: Any, rng: np.random.Generator) -> Callable[[], np.ndarray] | None:
    kind = cfg.kind
    if kind == "none":
        return None
    if kind == "uniform":
        low, high = cfg.low_s, cfg.high_s
        return lambda: rng.uniform(low, high, _BLOCK)
    if kind == "normal":
        mean, std = cfg.mean_s, cfg.std_s

        def draw() -> np.ndarray:
            x = rng.normal(mean, std, _BLOCK)
            return x[x >= 0.0]

        return draw
    if kind == "exponential":
        mean = cfg.mean_s
        return lambda: rng.exponential(mean, _BLOCK)
    if kind == "pareto":
        scale, alpha = cfg.scale_s, cfg.alpha
        return lambda: scale * rng.pareto(alpha, _BLOCK)
    raise ValueError(f"unknown jitter kind {kind!r}")


def _merge(windows: tuple[tuple[float, float], ...]) -> tuple[list[float], list[float]]:
    merged: list[list[float]] = []
    for start, end in sorted(windows):
        if merged and start <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], end)
        else:
            merged.append([start, end])
    return [w[0] for w in merged], [w[1] for w in merged]


@dataclass(frozen=True)
class ImpairmentSummary:
    """Ground-truth statistics of a link over the calls recorded so far.

    Delay statistics (s) are over delivered copies (duplicates included). ``loss_runs``:
    lengths (samples) of runs of consecutive dropped samples, any reason; ``bad_runs``:
    lengths of stays in the Gilbert-Elliott bad state (empty for other loss models); runs
    cut by the end of the log are included. ``reordered``: delivered copies arriving before
    a copy of an earlier call (arrival = t_s + delay).
    """

    n: int
    delivered: int
    dropped: int
    dropped_by_reason: dict[str, int]
    duplicates: int
    held: int
    reordered: int
    loss_rate: float
    delay_mean_s: float
    delay_p50_s: float
    delay_p99_s: float
    delay_max_s: float
    loss_runs: np.ndarray = field(repr=False)
    bad_runs: np.ndarray = field(repr=False)

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (run lengths summarised by count, mean and max)."""
        out: dict[str, Any] = {
            k: getattr(self, k)
            for k in (
                "n", "delivered", "dropped", "duplicates", "held", "reordered", "loss_rate",
                "delay_mean_s", "delay_p50_s", "delay_p99_s", "delay_max_s",
            )
        }
        out["dropped_by_reason"] = dict(self.dropped_by_reason)
        for name in ("loss_runs", "bad_runs"):
            runs = getattr(self, name)
            out[name] = {
                "count": int(runs.size),
                "mean": float(runs.mean()) if runs.size else math.nan,
                "max": int(runs.max()) if runs.size else 0,
            }
        return out


def _runs(flags: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in a 1-D boolean array."""
    if flags.size == 0:
        return np.zeros(0, dtype=np.int64)
    padded = np.concatenate(([False], flags.astype(bool), [False]))
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return (edges[1::2] - edges[0::2]).astype(np.int64)


class LinkImpairment:
    """Seeded, reproducible impairment of one link; records ground truth per call.

    Parameters
    ----------
    config
        The validated link configuration (``IDEAL`` for none).
    seed
        Seed of ``numpy.random.PCG64``; the same seed gives the same decisions.
    record
        Keep the per-call log (``columns()``, ``summary()``). Off saves memory in long runs.

    Notes
    -----
    Satisfies the harness's ``Link`` protocol: ``decide(t_s) -> Sequence[float]``.
    """

    def __init__(self, config: ImpairmentConfig, seed: int, record: bool = True) -> None:
        if not isinstance(config, ImpairmentConfig):
            raise ValueError(f"config must be an ImpairmentConfig, got {type(config).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.config = config
        self.seed = int(seed)
        self.record = record
        self._ideal = config.is_ideal
        base = np.random.PCG64(self.seed)
        rng_loss = np.random.Generator(base)
        rng_jit = np.random.Generator(base.jumped(1))
        rng_reo = np.random.Generator(base.jumped(2))
        rng_dup = np.random.Generator(base.jumped(3))

        self._delay = float(config.delay_s)
        jd = _jitter_draw(config.jitter, rng_jit)
        self._jitter = _Stream(jd) if jd is not None else None

        loss = config.loss
        self._loss_kind = loss.kind
        self._loss_u = _Stream(lambda: rng_loss.random(_BLOCK))
        self._p_loss = float(loss.p) if loss.kind == "bernoulli" else 0.0
        self._ge_bad = False
        if loss.kind == "gilbert_elliott":
            self._p_gb = float(loss.p_good_to_bad)
            self._p_bg = float(loss.p_bad_to_good)
            self._l_good = float(loss.loss_in_good)
            self._l_bad = float(loss.loss_in_bad)
            pi_bad = self._p_gb / (self._p_gb + self._p_bg)
            self._ge_bad = self._loss_u.next() < pi_bad

        self._dup_p = float(config.duplicate_p)
        self._dup_u = _Stream(lambda: rng_dup.random(_BLOCK))
        self._reo_p = float(config.reorder.p)
        self._reo_hold = float(config.reorder.delay_s)
        self._reo_u = _Stream(lambda: rng_reo.random(_BLOCK))
        self._out_start, self._out_end = _merge(config.outages)

        self._seq: list[int] = []
        self._t: list[float] = []
        self._d1: list[float] = []
        self._d2: list[float] = []
        self._reason: list[str] = []
        self._dup: list[bool] = []
        self._held: list[bool] = []
        self._bad: list[bool] = []

    # ----------------------------------------------------------------- per call

    def _copy_delay(self) -> tuple[float, bool]:
        d = self._delay
        if self._jitter is not None:
            d += self._jitter.next()
        held = False
        if self._reo_p > 0.0:
            if self._reo_u.next() < self._reo_p:
                d += self._reo_hold
                held = True
        return d, held

    def decide(self, t_s: float, seq: int | None = None) -> list[float]:
        """Delays (s) of the copies of the sample received at ``t_s`` to deliver.

        Parameters
        ----------
        t_s
            Run-clock time (s) at which the bus handed the sample over (outages use it).
        seq
            The sample's sequence number, recorded in the log (-1 when None).

        Returns
        -------
        list[float]
            ``[]`` when dropped, ``[d]`` normally, ``[d, d_dup]`` when duplicated (the
            duplicate has its own jitter and hold draw). Delays are >= ``delay_s``.
        """
        if self._ideal:
            if self.record:
                self._log(seq, t_s, 0.0, math.nan, "", False, False, False)
            return [0.0]

        # Loss: fixed draws per call from the loss stream.
        reason = ""
        bad = self._ge_bad
        kind = self._loss_kind
        if kind == "bernoulli":
            if self._loss_u.next() < self._p_loss:
                reason = "bernoulli"
        elif kind == "gilbert_elliott":
            if self._loss_u.next() < (self._l_bad if bad else self._l_good):
                reason = "burst" if bad else "bernoulli"
            v = self._loss_u.next()
            self._ge_bad = (v >= self._p_bg) if bad else (v < self._p_gb)

        # Delays: always two copies' worth of draws, so loss never shifts the jitter stream.
        d1, held1 = self._copy_delay()
        d2, held2 = self._copy_delay()
        dup = self._dup_p > 0.0 and self._dup_u.next() < self._dup_p

        if self._out_start:
            i = bisect.bisect_right(self._out_start, t_s) - 1
            if i >= 0 and t_s < self._out_end[i]:
                reason = "outage"

        if reason:
            if self.record:
                self._log(seq, t_s, math.nan, math.nan, reason, False, False, bad)
            return []
        if self.record:
            self._log(seq, t_s, d1, d2 if dup else math.nan, "", dup, held1, bad)
        return [d1, d2] if dup else [d1]

    def _log(
        self, seq: int | None, t_s: float, d1: float, d2: float, reason: str, dup: bool,
        held: bool, bad: bool,
    ) -> None:
        self._seq.append(-1 if seq is None else seq)
        self._t.append(t_s)
        self._d1.append(d1)
        self._d2.append(d2)
        self._reason.append(reason)
        self._dup.append(dup)
        self._held.append(held)
        self._bad.append(bad)

    # ----------------------------------------------------------------- ground truth

    def __len__(self) -> int:
        return len(self._t)

    def columns(self) -> dict[str, np.ndarray]:
        """The per-call log, one row per ``decide`` call, as equal-length columns.

        ``seq`` (int64, -1 = not given), ``t_s`` (s), ``delay_s`` (s, first copy, NaN when
        dropped), ``dup_delay_s`` (s, NaN when no duplicate), ``dropped`` (bool), ``reason``
        (str: one of ``DROP_REASONS`` or ""), ``duplicate`` (bool), ``held`` (bool: the first
        copy got the reorder hold), ``ge_bad`` (bool: Gilbert-Elliott state for this sample).
        """
        reason = np.array(self._reason, dtype="<U9")
        return {
            "seq": np.array(self._seq, dtype=np.int64),
            "t_s": np.array(self._t, dtype=np.float64),
            "delay_s": np.array(self._d1, dtype=np.float64),
            "dup_delay_s": np.array(self._d2, dtype=np.float64),
            "dropped": reason != "",
            "reason": reason,
            "duplicate": np.array(self._dup, dtype=bool),
            "held": np.array(self._held, dtype=bool),
            "ge_bad": np.array(self._bad, dtype=bool),
        }

    def summary(self) -> ImpairmentSummary:
        """Counts by drop reason, run lengths and delay statistics of the log so far."""
        c = self.columns()
        n = int(c["t_s"].size)
        dropped = c["dropped"]
        delays = np.concatenate((c["delay_s"][~dropped], c["dup_delay_s"][c["duplicate"]]))
        # Reordering: arrival earlier than the latest arrival of any earlier call's copies.
        arrivals = c["t_s"] + c["delay_s"]
        dup_arr = c["t_s"] + c["dup_delay_s"]
        reordered = 0
        latest = -math.inf
        for a, b in zip(arrivals.tolist(), dup_arr.tolist(), strict=True):
            for x in (a, b):
                if x == x and x < latest:  # x == x: not NaN
                    reordered += 1
            for x in (a, b):
                if x == x and x > latest:
                    latest = x
        by_reason = {r: int(np.count_nonzero(c["reason"] == r)) for r in DROP_REASONS}
        def stat(f: Callable[[np.ndarray], Any]) -> float:
            return float(f(delays)) if delays.size else math.nan

        return ImpairmentSummary(
            n=n,
            delivered=n - int(dropped.sum()),
            dropped=int(dropped.sum()),
            dropped_by_reason=by_reason,
            duplicates=int(c["duplicate"].sum()),
            held=int(c["held"].sum()),
            reordered=reordered,
            loss_rate=float(dropped.mean()) if n else math.nan,
            delay_mean_s=stat(np.mean),
            delay_p50_s=stat(lambda x: np.percentile(x, 50)),
            delay_p99_s=stat(lambda x: np.percentile(x, 99)),
            delay_max_s=stat(np.max),
            loss_runs=_runs(dropped),
            bad_runs=_runs(c["ge_bad"]) if self._loss_kind == "gilbert_elliott"
            else np.zeros(0, dtype=np.int64),
        )


# --------------------------------------------------------------------------- real time


class ReleaseQueue:
    """Min-heap of items by release time, for delivering delayed copies in real time.

    ``push(release_time_s, item)``; ``pop_due(now_s)`` returns every item with release time
    <= ``now_s``, in release order (ties in push order).
    """

    __slots__ = ("_heap", "_count")

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Any]] = []
        self._count = 0

    def push(self, release_time_s: float, item: Any) -> None:
        """Queue ``item`` for release at ``release_time_s`` (s, any consistent clock)."""
        if release_time_s != release_time_s:
            raise ValueError("release_time_s must not be NaN")
        heapq.heappush(self._heap, (release_time_s, self._count, item))
        self._count += 1

    def pop_due(self, now_s: float) -> list[Any]:
        """Remove and return the items due at ``now_s`` (s), earliest release first."""
        heap = self._heap
        out: list[Any] = []
        while heap and heap[0][0] <= now_s:
            out.append(heapq.heappop(heap)[2])
        return out

    def next_release_s(self) -> float | None:
        """Release time (s) of the earliest queued item, None when empty."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)
