"""Eq. (7), (14), (15), (25): the GPI observer, exactly discretised for a digital controller.

For each of ``axes`` independent outputs y (one column of the state), with n phase states
e1..en and p disturbance states z1..zp (N = n + p; rows of ``xi`` in that order):

    e_i'  = e_{i+1} + l_{N-i} (y - e1)        i = 1..n-1
    e_n'  = b + z1  + l_p (y - e1)            b: the known input term
    z_j'  = z_{j+1} + l_{p-j} (y - e1)        j = 1..p-1
    z_p'  =           l_0 (y - e1)

i.e. xi' = (A - L C) xi + B b + L y with A the upper shift matrix (``A_cont``), C = [1, 0, ...],
B = unit vector on row n, L[j] = l_{N-1-j}. The estimation error obeys
s^N + l_{N-1} s^(N-1) + ... + l_0 (eq. 27).

Discretisation: over a step of dt with y and b held constant (zero-order hold) the update is
exact:  xi_{k+1} = Ad xi_k + Bd b_k + Ld y_k, with [Ad, Bd, Ld] the top block row of
expm([[A - L C, B, L], [0, 0, 0]] dt). The matrix exponential is computed here in numpy only
(:func:`expm`: scaling and squaring with a [13/13] Pade approximant, Higham 2005) on a diagonally
balanced matrix (state j scaled by r^j, r = l_0^(1/N) ~ the pole magnitude), so it is accurate
from 50 Hz to 2 kHz although the gains span six decades. Matrices are cached per dt quantised to
1 ns in a bounded LRU (64 entries): every caller in this tool steps by the constant nominal period
(the harness, the virtual clock, and the real-time loop, which ticks on the nominal grid and
catches up when late: formation/process/rt_loop.py), so Phi is computed once per run and every later
step is a cache hit (a step by the same dt as the last one reuses its Phi without a look-up); a
caller stepping by measured elapsed times would miss on nearly every step.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

_PADE13 = (
    64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
    129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
    40840800.0, 960960.0, 16380.0, 182.0, 1.0,
)
_THETA13 = 5.371920351148152
_CACHE_SIZE = 64
_NS = 1e-9


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential of a square float matrix (numpy only).

    Scaling and squaring with the [13/13] Pade approximant (Higham 2005, Algorithm 2.3, the
    degree-13 branch only; accurate to a few ulps times the condition of the problem).

    Parameters
    ----------
    a : np.ndarray, shape (m, m)

    Returns
    -------
    np.ndarray, shape (m, m)
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"expm needs a square matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("expm: matrix has non-finite entries")
    norm1 = float(np.max(np.sum(np.abs(a), axis=0))) if a.size else 0.0
    s = max(0, int(math.ceil(math.log2(norm1 / _THETA13)))) if norm1 > 0.0 else 0
    a = a / (2.0**s)
    b = _PADE13
    ident = np.eye(a.shape[0])
    a2 = a @ a
    a4 = a2 @ a2
    a6 = a2 @ a4
    u = a @ (a6 @ (b[13] * a6 + b[11] * a4 + b[9] * a2)
             + b[7] * a6 + b[5] * a4 + b[3] * a2 + b[1] * ident)
    v = (a6 @ (b[12] * a6 + b[10] * a4 + b[8] * a2)
         + b[6] * a6 + b[4] * a4 + b[2] * a2 + b[0] * ident)
    r = np.linalg.solve(v - u, v + u)
    for _ in range(s):
        r = r @ r
    return r


def _copy_of(attr: str, doc: str) -> property:
    """A read-only matrix attribute: a copy of ``self.<attr>`` (callers cannot alter the model)."""

    def copy(self: GPIObserver) -> np.ndarray:
        matrix: np.ndarray = getattr(self, attr)
        return matrix.copy()

    return property(copy, doc=doc)


class GPIObserver:
    """Eq. (7): GPI observer for ``axes`` independent outputs, exact ZOH discretisation.

    Parameters
    ----------
    l : np.ndarray, shape (n + p,)
        Gains l_0..l_{n+p-1} (``agents.gains.observer_gains``); all > 0 (Hurwitz).
    n : int
        Number of phase states (2: position and velocity).
    axes : int
        Number of independent outputs (2: x and y).

    Attributes
    ----------
    xi : np.ndarray, shape (n + p, axes)
        Observer state (a copy): rows e1..en, z1..zp.
    """

    def __init__(self, l: np.ndarray, n: int = 2, axes: int = 2) -> None:  # noqa: E741
        gains = np.asarray(l, dtype=np.float64).reshape(-1)
        if int(n) != n or n < 1:
            raise ValueError(f"GPIObserver: n must be an integer >= 1, got {n!r}")
        if int(axes) != axes or axes < 1:
            raise ValueError(f"GPIObserver: axes must be an integer >= 1, got {axes!r}")
        if gains.size < n:
            raise ValueError(f"GPIObserver: need at least n = {n} gains, got {gains.size}")
        if not np.all(np.isfinite(gains)) or np.any(gains <= 0.0):
            raise ValueError(f"GPIObserver: gains must be finite and > 0, got {gains.tolist()}")
        self.n = int(n)
        self.axes = int(axes)
        self.N = int(gains.size)
        self.p = self.N - self.n
        self.l = gains.copy()
        N = self.N
        self._A = np.eye(N, k=1)
        self._L = self.l[::-1].copy()  # L[j] = l_{N-1-j}
        self._B = np.zeros(N)
        self._B[self.n - 1] = 1.0
        self._C = np.zeros(N)
        self._C[0] = 1.0
        self._A_err = self._A - np.outer(self._L, self._C)
        self._r = float(self.l[0] ** (1.0 / N))
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        # Work arrays: w = [xi; b; y] of shape (N + 2, axes); xi_{k+1} = Phi @ w.
        self._w = np.zeros((N + 2, self.axes))
        self._tmp = np.zeros((N, self.axes))
        self._est_rows = np.array([0, 1, self.n]) if self.n >= 2 and self.p >= 1 else None
        self._last: tuple[float, np.ndarray] | None = None  # (dt_s, Phi) of the last step

    # --- matrices -------------------------------------------------------------------------
    A_cont = _copy_of("_A", "Continuous error-free model matrix A (upper shift), shape (N, N).")
    A_err = _copy_of("_A_err", "A - L C, the estimation-error dynamics, shape (N, N); "
                               "eigenvalues = design poles.")
    L = _copy_of("_L", "Output-injection column L, shape (N,), L[j] = l_{N-1-j}.")
    B = _copy_of("_B", "Input column B, shape (N,): b enters row n - 1 (e_n').")

    def _phi(self, dt_s: float) -> np.ndarray:
        if not (dt_s > 0.0 and dt_s < 1e6):
            raise ValueError(f"GPIObserver: dt_s must be finite and > 0, got {dt_s!r}")
        key = round(dt_s * 1e9)
        phi = self._cache.get(key)
        if phi is not None:
            self._cache.move_to_end(key)
            return phi
        if key <= 0:
            raise ValueError(f"GPIObserver: dt_s = {dt_s!r} s rounds to 0 ns")
        phi = self._compute_phi(key * _NS)
        self._cache[key] = phi
        if len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return phi

    def _compute_phi(self, dt: float) -> np.ndarray:
        N, n, r = self.N, self.n, self._r
        z = np.zeros((N + 2, N + 2))
        z[:N, :N] = self._A_err
        z[:N, N] = self._B
        z[:N, N + 1] = self._L
        # Diagonal balancing D = diag(r^0..r^{N-1}, r^n, 1): expm(Z) = D expm(D^-1 Z D) D^-1.
        d = np.concatenate([r ** np.arange(N, dtype=np.float64), [r**n, 1.0]])
        zb = (z * dt) * d[None, :] / d[:, None]
        eb = expm(zb)
        e = eb * d[:, None] / d[None, :]
        return np.ascontiguousarray(e[:N, :])

    def discrete_matrices(self, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact ZOH matrices over dt: xi_{k+1} = Ad xi_k + Bd b_k + Ld y_k.

        Parameters
        ----------
        dt_s : float
            Step, s (quantised to 1 ns).

        Returns
        -------
        Ad : np.ndarray, shape (N, N)
        Bd : np.ndarray, shape (N,)
        Ld : np.ndarray, shape (N,)
        """
        phi = self._phi(float(dt_s))
        N = self.N
        return phi[:, :N].copy(), phi[:, N].copy(), phi[:, N + 1].copy()

    # --- state ----------------------------------------------------------------------------
    def reset(self, y0: np.ndarray, e2_0: np.ndarray | float = 0.0) -> None:
        """Choice 3: e1 = y0, e2 = e2_0 (when n >= 2), every other row (and z) = 0.

        Parameters
        ----------
        y0 : np.ndarray, shape (axes,)
            Initial output (m).
        e2_0 : np.ndarray, shape (axes,) or float
            Initial second phase state (m/s).
        """
        y0 = np.asarray(y0, dtype=np.float64)
        if y0.shape != (self.axes,) or not np.all(np.isfinite(y0)):
            raise ValueError(f"GPIObserver.reset: y0 must be finite, shape ({self.axes},)")
        self._w[:] = 0.0
        self._w[0] = y0
        if self.n >= 2:
            self._w[1] = e2_0
        elif np.any(np.asarray(e2_0) != 0.0):
            raise ValueError("GPIObserver.reset: e2_0 given but n = 1")

    def step(self, dt_s: float, y: np.ndarray, b: np.ndarray) -> None:
        """Advance the state by dt with y and b held (exact ZOH).

        Parameters
        ----------
        dt_s : float
            Elapsed time, s (the nominal control period in this tool: a cache hit).
        y : np.ndarray, shape (axes,)
            Output held over the step (m).
        b : np.ndarray, shape (axes,)
            Known input term held over the step (m/s^n).
        """
        last = self._last
        if last is not None and last[0] == dt_s:  # the nominal period again: no look-up
            phi = last[1]
        else:
            phi = self._phi(dt_s)
            self._last = (dt_s, phi)
        w = self._w
        N = self.N
        w[N] = b
        w[N + 1] = y
        np.matmul(phi, w, out=self._tmp)
        w[:N] = self._tmp

    def estimates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(e_hat, e2_hat, z1), each shape (axes,), copies, in one call (cheap per tick)."""
        if self.n < 2 or self.p < 1:
            raise ValueError("GPIObserver.estimates needs n >= 2 and p >= 1")
        rows = self._w[self._est_rows]
        return rows[0], rows[1], rows[2]

    @property
    def xi(self) -> np.ndarray:
        """Observer state, shape (N, axes), a copy."""
        return self._w[: self.N].copy()

    @property
    def e_hat(self) -> np.ndarray:
        """Row e1, shape (axes,), a copy."""
        row: np.ndarray = self._w[0]
        return row.copy()

    @property
    def e2_hat(self) -> np.ndarray:
        """Row e2, shape (axes,), a copy (requires n >= 2)."""
        if self.n < 2:
            raise ValueError("GPIObserver: e2_hat needs n >= 2")
        row: np.ndarray = self._w[1]
        return row.copy()

    @property
    def z1(self) -> np.ndarray:
        """Row z1 (the disturbance estimate), shape (axes,), a copy (requires p >= 1)."""
        if self.p < 1:
            raise ValueError("GPIObserver: z1 needs p >= 1")
        row: np.ndarray = self._w[self.n]
        return row.copy()
