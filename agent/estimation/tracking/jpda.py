"""Exact JPDA association marginals (placeholder: enumeration; being replaced)."""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import NDArray


def jpda_marginals(
    likelihood: NDArray[np.float64], p_detect: float, clutter_density: float, p_gate: float = 1.0
) -> NDArray[np.float64]:
    """beta[i, 0]: track i had no measurement; beta[i, j + 1]: measurement j is track i's."""
    lik = np.asarray(likelihood, dtype=np.float64)
    n, m = lik.shape
    w = p_detect * lik / clutter_density
    miss = 1.0 - p_detect * p_gate
    beta = np.zeros((n, m + 1))
    total = 0.0
    for choice in itertools.product(range(m + 1), repeat=n):
        used = [c for c in choice if c > 0]
        if len(used) != len(set(used)):
            continue
        weight = 1.0
        for i, c in enumerate(choice):
            weight *= miss if c == 0 else w[i, c - 1]
        if weight == 0.0:
            continue
        total += weight
        for i, c in enumerate(choice):
            beta[i, c] += weight
    return beta / total if total > 0 else beta
