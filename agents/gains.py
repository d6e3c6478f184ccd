"""Eq. (7), (27): GPI observer gains l_0..l_{n+p-1}; controller gains k0, k1.

The observer's estimation error obeys s^(n+p) + l_{n+p-1} s^(n+p-1) + ... + l_1 s + l_0 = 0
(eq. 27 for n = 2, p = 3). The gains are the coefficients of prod_i (s - pole_i).

Poles come either explicitly (``ObserverDesign.poles``) or from the paper's factors
(zeta, wn, p). Deviation: the paper writes the design polynomial as
(s^2 + 2 zeta wn s + wn^2)(s + p), which is only third order; for the fifth-order observer it is
read as (s^2 + 2 zeta wn s + wn^2)^2 (s + p). In general, for N = n + p states the quadratic factor
is repeated N // 2 times and (s + p) is added once if N is odd. Defaults (zeta = 1, wn = p = 20)
give (s + 20)^5: l4..l0 = 100, 4000, 8e4, 8e5, 3.2e6.
"""

from __future__ import annotations

import math

import numpy as np

from agents.config import ControllerDesign, ObserverDesign

_PAIR_RTOL = 1e-9


def _check_positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def _check_poles(poles: np.ndarray, count: int) -> None:
    if poles.shape != (count,):
        raise ValueError(f"observer needs n + p = {count} poles, got {poles.size}")
    if not np.all(np.isfinite(poles)):
        raise ValueError(f"observer poles must be finite, got {poles.tolist()}")
    if np.any(poles.real >= 0.0):
        raise ValueError(
            f"observer poles must lie in the open left half plane, got {poles.tolist()}"
        )
    # Conjugate pairs: every pole with a non-zero imaginary part has its conjugate.
    scale = float(np.max(np.abs(poles)))
    unmatched = [complex(q) for q in poles if abs(q.imag) > _PAIR_RTOL * scale]
    while unmatched:
        q = unmatched.pop()
        dist = [abs(r - q.conjugate()) for r in unmatched]
        if not dist or min(dist) > 1e-9 * scale:
            raise ValueError(f"observer pole {q} has no complex-conjugate partner")
        unmatched.pop(int(np.argmin(dist)))


def observer_poles(design: ObserverDesign, n: int = 2) -> np.ndarray:
    """Eq. (27): the n + p poles of the observer's estimation error dynamics, rad/s.

    Parameters
    ----------
    design : ObserverDesign
        Explicit ``poles`` or (``zeta``, ``wn_radps``, ``p_radps``); ``disturbance_order`` = p.
    n : int
        Number of phase states (2 for the cars: position and velocity).

    Returns
    -------
    np.ndarray, shape (n + p,), complex
        Poles (a real pole has a zero imaginary part).

    Raises
    ------
    ValueError
        Wrong count, a pole not in the open left half plane, a complex pole without its
        conjugate, or non-positive zeta, wn, p.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    p_order = design.disturbance_order
    if int(p_order) != p_order or p_order < 0:
        raise ValueError(f"disturbance_order must be an integer >= 0, got {p_order!r}")
    count = int(n) + int(p_order)
    if design.poles is not None:
        poles = np.asarray([complex(q) for q in design.poles], dtype=complex)
        _check_poles(poles, count)
        return poles
    zeta = _check_positive("zeta", design.zeta)
    wn = _check_positive("wn_radps", design.wn_radps)
    p_real = _check_positive("p_radps", design.p_radps)
    root = np.sqrt(complex(zeta * zeta - 1.0))
    pair = [-zeta * wn + wn * root, -zeta * wn - wn * root]
    if zeta >= 1.0:  # real roots: drop the zero imaginary parts exactly
        pair = [complex(q.real, 0.0) for q in pair]
    poles_list: list[complex] = []
    for _ in range(count // 2):
        poles_list.extend(pair)
    if count % 2:
        poles_list.append(complex(-p_real, 0.0))
    poles = np.asarray(poles_list, dtype=complex)
    _check_poles(poles, count)
    return poles


def observer_gains(design: ObserverDesign, n: int = 2) -> np.ndarray:
    """Eq. (7), (27): observer gains l with l[i] = l_i, i = 0..n+p-1.

    s^(n+p) + l[n+p-1] s^(n+p-1) + ... + l[0] = prod (s - pole).

    Parameters
    ----------
    design : ObserverDesign
        See :func:`observer_poles`.
    n : int
        Number of phase states.

    Returns
    -------
    np.ndarray, shape (n + p,), float64
        l_0 (units 1/s^(n+p)) .. l_{n+p-1} (1/s).
    """
    poles = observer_poles(design, n)
    coeffs = np.poly(poles)  # highest power first, leading 1
    coeffs = np.real_if_close(coeffs, tol=1e6).real.astype(np.float64)
    return coeffs[1:][::-1].copy()


def controller_gains(design: ControllerDesign) -> tuple[float, float]:
    """Controller gains (k0, k1) from s^2 + 2 zeta_c wn_c s + wn_c^2.

    Returns
    -------
    tuple[float, float]
        k0 = wn_c^2 (1/s^2), k1 = 2 zeta_c wn_c (1/s).
    """
    zeta = _check_positive("zeta_c", design.zeta_c)
    wn = _check_positive("wn_c_radps", design.wn_c_radps)
    return wn * wn, 2.0 * zeta * wn
