"""String stability of a follower chain: the linearised sampled-data transfer from the
predecessor's path to the follower's path, its peak, and the amplification along the chain.

Model (one axis, after the clutch, c = 1; ``agents/linear_model.py`` for the loop itself):

- The predecessor's path R(t) is sampled at its publish instants (exact positions, no noise) and
  the follower evaluates the zero-phase least-squares fit of ``agents/delayed_reference.py`` at
  t - T: the reconstructed position r_k = sum_i w0_i R(s_i) and, with the option
  ``feedforward = "reference_acceleration"``, the acceleration f_k = sum_i w2_i R(s_i), over the
  samples s_i of the fit window around t_k - T (the window rule of
  ``ReferenceHistory.evaluate``). For R = exp(j w t) these are D0(w) R(t_k - T) and D2(w)
  R(t_k - T), averaged over the phases of t_k - T relative to the publish grid (the loop is
  periodically time varying when the rates differ; the average is its time-invariant part).
- The digital loop (ZOH, exact observer discretisation, eq. (22), (25)) maps (r_k, f_k) to the
  follower's sampled path: X(z) = G_r(z) r + G_a(z) f (``sampled_state_space_inputs``).

So the transfer from the predecessor's path to the follower's path is, at z = exp(j w dt),

    H(w) = [D0(w) G_r(z) + D2(w) G_a(z)] exp(-j w T)          (|exp(-j w T)| = 1)

and the local errors obey e_{k+1}(w) = H_{k+1}(w) e_k(w): the peak error of a disturbance at
frequency w grows by |H(w)| per car, by prod_j |H_j(w)| after k cars. The chain is (strictly)
string stable when sup_w |H_j(w)| <= 1 for every follower j. The prediction is linear: it holds
for small perturbations of a car that already tracks (not for the start-up transient of cars
far off their references, whose size is set by the offset rule and the clutch).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents.config import CarConfig, SimConfig
from agents.formation_graph import FormationGraph
from agents.linear_model import LoopGains, loop_gains, sampled_state_space_inputs

#: |H| at or below 1 + this counts as "not amplifying" (round-off of the frequency response).
STABLE_TOLERANCE = 1e-9
#: Reference chain length for the verdict's "growth over N cars" figure.
VERDICT_CARS = 100
#: Frequency grid of the sweep: points per decade, and the lowest frequency, rad/s.
POINTS_PER_DECADE = 400
OMEGA_MIN_RADPS = 1e-2


def fit_weights(
    offsets_s: np.ndarray, degree: int, accel_at_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares polynomial weights for the value at offset 0 and the second derivative at
    offset ``accel_at_s``.

    Parameters
    ----------
    offsets_s : np.ndarray, shape (m,)
        Sample times relative to the query time, s (distinct).
    degree : int
        Polynomial degree (lowered to m - 1 when there are too few samples).
    accel_at_s : float
        Where the second derivative is taken, s from the query time.

    Returns
    -------
    w0, w2 : np.ndarray, shape (m,)
        p(0) = w0 . x and p''(accel_at_s) = w2 . x for the fit through the samples x.
    """
    tau = np.asarray(offsets_s, dtype=np.float64)
    deg = min(int(degree), tau.size - 1)
    scale = max(float(np.max(np.abs(tau))), 1e-12)
    u = tau / scale
    V = np.vander(u, deg + 1, increasing=True)
    pinv = np.linalg.pinv(V)  # (deg + 1, m): coefficients of u^k
    w0 = pinv[0]
    ua = float(accel_at_s) / scale
    w2 = np.zeros_like(tau)
    for k in range(2, deg + 1):  # p'' = sum_k k (k - 1) beta_k u^(k-2) / scale^2
        w2 = w2 + k * (k - 1) * ua ** (k - 2) * pinv[k]
    return w0, w2 / scale**2


def _window(offsets: np.ndarray, half_window_s: float, degree: int) -> np.ndarray:
    """The samples ``ReferenceHistory.evaluate`` fits at query offset 0 (sorted ``offsets``)."""
    n = offsets.size
    side = max(1, (degree + 1) // 2)
    mid = int(np.searchsorted(offsets, 0.0, side="left"))
    lo = min(int(np.searchsorted(offsets, -half_window_s, side="left")), max(0, mid - side))
    hi = max(int(np.searchsorted(offsets, half_window_s, side="right")), min(n, mid + side))
    while hi - lo < degree + 1 and (lo > 0 or hi < n):
        if lo > 0:
            lo -= 1
        if hi - lo < degree + 1 and hi < n:
            hi += 1
    return offsets[lo:hi]


def reconstruction_response(
    omega_radps: np.ndarray,
    half_window_s: float,
    degree: int,
    publish_rate_hz: float,
    control_rate_hz: float,
) -> tuple[np.ndarray, np.ndarray]:
    """D0(w), D2(w): the fit's value at t - T and its second derivative at t - T + dt/2 (the
    feed-forward, ``agents.car``: the held input's mean over the tick) for R = exp(j w t),
    relative to R(t - T).

    Averaged over the phases of the query time on the publish grid: the query times are on the
    control grid, so the phases are i / control_rate mod 1 / publish_rate (i = 0, 1, ...).

    Returns
    -------
    D0, D2 : np.ndarray, complex, shape like ``omega_radps``
        Exact would be 1 and -w^2.
    """
    w = np.asarray(omega_radps, dtype=np.float64)
    dp = 1.0 / float(publish_rate_hz)
    ratio = float(control_rate_hz) / float(publish_rate_hz)
    m = int(round(ratio)) if abs(ratio - round(ratio)) < 1e-9 and ratio >= 1.0 else 32
    phases = (np.arange(m) * (dp / m)) if m > 1 else np.zeros(1)
    j = np.arange(-int(math.ceil(half_window_s / dp)) - degree - 3,
                  int(math.ceil(half_window_s / dp)) + degree + 4)
    D0 = np.zeros(w.shape, dtype=complex)
    D2 = np.zeros(w.shape, dtype=complex)
    for phi in phases:
        offsets = _window(j * dp - phi, float(half_window_s), int(degree))
        w0, w2 = fit_weights(offsets, degree, 0.5 / float(control_rate_hz))
        E = np.exp(1j * np.multiply.outer(w, offsets))
        D0 += E @ w0
        D2 += E @ w2
    return D0 / phases.size, D2 / phases.size


@dataclass(frozen=True, slots=True)
class FollowerLoop:
    """What the transfer of one follower depends on (cars with equal loops share one curve)."""

    gains: LoopGains
    feedforward: bool
    half_window_s: float
    degree: int
    control_rate_hz: float
    publish_rate_hz: float

    @classmethod
    def of(cls, car: CarConfig, control_rate_hz: float, publish_rate_hz: float) -> FollowerLoop:
        """The loop of a follower's configuration."""
        return cls(
            gains=loop_gains(car),
            feedforward=car.follower.feedforward != "none",
            half_window_s=float(car.reconstruction.half_window_s),
            degree=int(car.reconstruction.degree),
            control_rate_hz=float(control_rate_hz),
            publish_rate_hz=float(publish_rate_hz),
        )

    def key(self) -> tuple[object, ...]:
        """Hashable identity of the loop."""
        g = self.gains
        return (tuple(np.asarray(g.l).tolist()), g.k0, g.k1, self.feedforward,
                self.half_window_s, self.degree, self.control_rate_hz, self.publish_rate_hz)

    def nyquist_radps(self) -> float:
        """pi / dt, rad/s."""
        return math.pi * self.control_rate_hz

    def transfer(self, omega_radps: np.ndarray) -> np.ndarray:
        """H(w), complex, one value per frequency (rad/s, below Nyquist)."""
        w = np.atleast_1d(np.asarray(omega_radps, dtype=np.float64))
        dt = 1.0 / self.control_rate_hz
        if np.any(np.abs(w) * dt >= math.pi):
            raise ValueError("FollowerLoop.transfer: a frequency is at or above Nyquist")
        Ad, Br, Ba, C = sampled_state_space_inputs(self.gains, dt)
        D0, D2 = reconstruction_response(w, self.half_window_s, self.degree,
                                         self.publish_rate_hz, self.control_rate_hz)
        # Diagonalise once: C (zI - Ad)^-1 B = sum_i (C v_i)(v_i^-1 B) / (z - lambda_i).
        lam, V = np.linalg.eig(Ad)
        Vi = np.linalg.inv(V)
        cv = C @ V
        z = np.exp(1j * w * dt)
        res = 1.0 / (z[:, None] - lam[None, :])
        Gr = res @ (cv * (Vi @ Br))
        Ga = res @ (cv * (Vi @ Ba))
        h: np.ndarray = D0 * Gr + (D2 * Ga if self.feedforward else 0.0)
        return h


def frequency_grid(nyquist_radps: float) -> np.ndarray:
    """Log-spaced frequencies from OMEGA_MIN_RADPS to just below Nyquist, rad/s."""
    top = 0.999 * nyquist_radps
    n = max(2, int(POINTS_PER_DECADE * math.log10(top / OMEGA_MIN_RADPS)))
    return np.logspace(math.log10(OMEGA_MIN_RADPS), math.log10(top), n)


def peak(loop: FollowerLoop) -> tuple[float, float]:
    """sup_w |H(w)| and the frequency where it is reached, rad/s (grid + local refinement)."""
    w = frequency_grid(loop.nyquist_radps())
    mag = np.abs(loop.transfer(w))
    i = int(np.argmax(mag))
    lo, hi = w[max(0, i - 1)], w[min(w.size - 1, i + 1)]
    fine = np.linspace(lo, hi, 201)
    fm = np.abs(loop.transfer(fine))
    k = int(np.argmax(fm))
    return float(fm[k]), float(fine[k])


def _product_peak(loops: Sequence[FollowerLoop], w: np.ndarray,
                  mags: Sequence[np.ndarray]) -> float:
    """sup_w prod_j |H_j(w)|: the grid maximum, refined between its neighbours."""
    prod = np.prod(np.vstack(mags), axis=0)
    i = int(np.argmax(prod))
    fine = np.linspace(w[max(0, i - 1)], w[min(w.size - 1, i + 1)], 201)
    fprod = np.ones_like(fine)
    for lp in loops:
        fprod = fprod * np.abs(lp.transfer(fine))
    return float(max(prod[i], np.max(fprod)))


@dataclass(frozen=True, slots=True)
class FollowerAnalysis:
    """String-stability figures of one follower.

    Attributes
    ----------
    car_id, follows : str
    depth : int
        Position k in the chain (the leader is 0).
    sup_gain : float
        sup_w |H(w)| of this follower's loop.
    peak_omega_radps : float
        Where the sup is reached, rad/s.
    amplification : float
        sup_w prod_j |H_j(w)| over the followers j from the leader down to this car: the
        predicted growth of the worst small perturbation of the leader's path after k cars.
    string_stable : bool
        sup_gain <= 1 + STABLE_TOLERANCE.
    """

    car_id: str
    follows: str
    depth: int
    sup_gain: float
    peak_omega_radps: float
    amplification: float
    string_stable: bool


@dataclass(frozen=True, slots=True)
class ChainAnalysis:
    """The analysis of a whole formation: one entry per follower, in chain order."""

    followers: tuple[FollowerAnalysis, ...]
    omega_radps: np.ndarray
    magnitude: dict[str, np.ndarray]  # car id -> |H(w)| on omega_radps

    @property
    def string_stable(self) -> bool:
        """Every follower's loop has sup |H| <= 1 (+ tolerance)."""
        return all(f.string_stable for f in self.followers)

    def verdict(self) -> str:
        """One line: string stable or not, with the worst loop and the growth it predicts."""
        if not self.followers:
            return "no followers: nothing to analyse"
        worst = max(self.followers, key=lambda f: f.sup_gain)
        last = self.followers[-1]
        where = f"{worst.peak_omega_radps:.3g} rad/s ({worst.car_id})"
        if self.string_stable:
            return (f"string stable: sup|H| = {worst.sup_gain:.6f} <= 1 for every follower "
                    f"(worst at {where})")
        growth = worst.sup_gain ** VERDICT_CARS
        return (f"NOT string stable: sup|H| = {worst.sup_gain:.6f} at {where}; a small "
                f"perturbation of the leader's path is predicted to grow "
                f"{last.amplification:.4g}x by {last.car_id} (depth {last.depth}), "
                f"{growth:.4g}x over {VERDICT_CARS} such cars")


def analyze(cfg: SimConfig) -> ChainAnalysis:
    """String-stability analysis of every follower of a formation (see the module docstring)."""
    graph = FormationGraph.of(cfg.cars)
    tm = cfg.timing
    by_id = {c.car_id: c for c in cfg.cars}
    loops: dict[str, FollowerLoop] = {}
    curves: dict[tuple[object, ...], tuple[np.ndarray, float, float]] = {}
    top = math.pi * float(tm.control_rate_hz)
    w = frequency_grid(top)
    for cid in graph.order:
        car = by_id[cid]
        if car.role != "follower":
            continue
        loop = FollowerLoop.of(car, tm.control_rate_hz, tm.publish_rate_hz)
        loops[cid] = loop
        if loop.key() not in curves:
            sup, w_pk = peak(loop)
            curves[loop.key()] = (np.abs(loop.transfer(w)), sup, w_pk)
    out: list[FollowerAnalysis] = []
    mags: dict[str, np.ndarray] = {}
    for cid in graph.order:
        if cid not in loops:
            continue
        mag, sup, w_pk = curves[loops[cid].key()]
        mags[cid] = mag
        path = [loops[j] for j in graph.path_from_leader(cid)]
        amp = _product_peak(path, w, [curves[lp.key()][0] for lp in path])
        out.append(FollowerAnalysis(
            car_id=cid, follows=str(by_id[cid].follows), depth=graph.depth[cid],
            sup_gain=sup, peak_omega_radps=w_pk, amplification=amp,
            string_stable=sup <= 1.0 + STABLE_TOLERANCE,
        ))
    return ChainAnalysis(followers=tuple(out), omega_radps=w, magnitude=mags)


def predicted_ratios(cfg: SimConfig, omega_radps: float) -> dict[str, float]:
    """|H_k(w)| per follower at one frequency: the predicted ratio of the car's steady local
    error amplitude to its predecessor's for a perturbation of the leader's path at w."""
    tm = cfg.timing
    out: dict[str, float] = {}
    for car in cfg.cars:
        if car.role == "follower":
            loop = FollowerLoop.of(car, tm.control_rate_hz, tm.publish_rate_hz)
            out[car.car_id] = float(np.abs(loop.transfer(np.array([omega_radps])))[0])
    return out


def format_table(result: ChainAnalysis) -> Sequence[str]:
    """The per-follower table and the verdict, one string per line."""
    lines = [f"{'car':<6} {'follows':<8} {'k':>3} {'sup|H|':>10} {'at rad/s':>9} "
             f"{'amplification after k':>22}"]
    for f in result.followers:
        lines.append(f"{f.car_id:<6} {f.follows:<8} {f.depth:>3} {f.sup_gain:>10.6f} "
                     f"{f.peak_omega_radps:>9.3g} {f.amplification:>22.6g}")
    lines.append(result.verdict())
    return lines
