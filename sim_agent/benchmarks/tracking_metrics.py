"""Scores of a multi-target tracker against the world's truth (benchmarks only).

OSPA (Schuhmacher, Vo and Vo 2008) with cut-off ``c`` and order ``p``: between a set of ``m``
estimates and ``n`` true positions (m <= n after swapping), the optimal assignment's cut-off
distances and ``c`` for each of the ``n - m`` unassigned truths, averaged over ``n``, to the
power 1/p. It charges localisation error and wrong counts on one scale (metres): 0 for a
perfect picture, ``c`` for one with nothing right. The assignment is scipy's
``linear_sum_assignment`` on the cut-off distances.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist


def ospa(estimates: ArrayLike, truths: ArrayLike, c_m: float = 1.0, p: float = 1.0) -> float:
    """OSPA distance (m) between two sets of 2-D points, each (k, 2); 0.0 when both are empty."""
    if c_m <= 0.0 or p < 1.0:
        raise ValueError(f"OSPA needs c > 0 and p >= 1, got c={c_m}, p={p}")
    x = np.asarray(estimates, dtype=np.float64).reshape(-1, 2)
    y = np.asarray(truths, dtype=np.float64).reshape(-1, 2)
    if len(x) > len(y):
        x, y = y, x
    m, n = len(x), len(y)
    if n == 0:
        return 0.0
    if m == 0:
        return float(c_m)
    d = np.minimum(cdist(x, y), c_m) ** p
    rows, cols = linear_sum_assignment(d)
    total = float(d[rows, cols].sum()) + (c_m**p) * (n - m)
    return float((total / n) ** (1.0 / p))
