"""Search from the belief: where the pursuers look while the evader is not tracked.

The score of a cell is the predicted belief Gaussian-weighted over :data:`SCORE_RADIUS_M`
around it, the mass a pursuer standing there would look at (ours: a cheap stand-in for the
footprint sums of Hespanha et al.). The search targets are the modes of
that score, at least :data:`MODE_SEPARATION_M` apart: the maximisers of the paper's eq. (8)
under its constraint that two vehicles cannot occupy the same cell. When a region is seen
empty its mass drops and the modes move on, so the team searches again from the belief
whenever the evader is lost.

With the path lengths from the team's start positions, the score is also weighted by the
hiding prior exp(d / HIDE_SCALE_M) (ours, used by the paper's policies before the first
detection; see :mod:`policies`): an evader hiding from the team is more likely far from it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.estimation import belief as bel
from agent.estimation.belief import BeliefGrid

SCORE_RADIUS_M = 1.2
MODE_SEPARATION_M = 4.0
HIDE_SCALE_M = 6.0


def score(
    bg: BeliefGrid, predicted: NDArray[np.float64], d_start: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """Belief mass around each cell (see the module docstring); given the path lengths (m)
    ``d_start`` from the start positions (one row per start, or one row of the nearest start's,
    :meth:`BeliefGrid.nearest_from`), times the hiding prior exp(d / HIDE_SCALE_M) of the
    distance d to the nearest start, scaled to 1 at the farthest cell."""
    s = bel.smoothed(bg, predicted, SCORE_RADIUS_M)
    if d_start is None or not len(d_start):
        return s
    d = d_start.min(axis=0) if d_start.ndim == 2 else d_start
    d = np.where(np.isfinite(d), d, 0.0)
    return s * np.exp((d - d.max()) / HIDE_SCALE_M)


def search_modes(
    bg: BeliefGrid, predicted: NDArray[np.float64], k: int, d_start: NDArray[np.float64] | None = None
) -> tuple[list[int], NDArray[np.float64]]:
    """The ``k`` best cells of the score, spread apart (best first), and the score itself."""
    s = score(bg, predicted, d_start)
    return bel.modes(bg, s, k, MODE_SEPARATION_M), s
