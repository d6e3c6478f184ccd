"""Eq. (28), (29): the clutch that engages the controllers smoothly after t = 0.

c(t) = 0 for t < 0, sin^8(pi t / (2 eps)) for 0 <= t < eps, 1 for t >= eps. It rises from 0 to 1
with zero first seven derivatives at t = 0 and zero first derivative at t = eps.
"""

from __future__ import annotations

import math


def clutch(t_s: float, eps_s: float) -> float:
    """Eq. (28), (29): clutch value c(t) in [0, 1].

    Parameters
    ----------
    t_s : float
        Time since the controllers engaged, s.
    eps_s : float
        Clutch duration epsilon, s (> 0).

    Returns
    -------
    float
        c(t).
    """
    if not (eps_s > 0.0 and math.isfinite(eps_s)):
        raise ValueError(f"clutch: eps_s must be finite and > 0, got {eps_s!r}")
    if math.isnan(t_s):
        raise ValueError("clutch: t_s is NaN")
    if t_s < 0.0:
        return 0.0
    if t_s >= eps_s:
        return 1.0
    return math.sin(math.pi * t_s / (2.0 * eps_s)) ** 8
