"""Linear models of the GPI observer, written independently of agents/ (for cross-checks)."""

from __future__ import annotations

import numpy as np


def observer_matrices(ls: tuple[float, ...], b_row: int = 1
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous observer xi' = A xi + Bb b + By e, xi = (e1, e2, z1, ...), gains first-row
    first (l_{N-1}, ..., l_0); b enters row ``b_row`` (1, e2', is right)."""
    n = len(ls)
    A = np.zeros((n, n))
    A[:, 0] = [-x for x in ls]
    for i in range(n - 1):
        A[i, i + 1] = 1.0
    Bb = np.zeros(n)
    Bb[b_row] = 1.0
    return A, Bb, np.array(ls)
