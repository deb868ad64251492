"""Evasion policies, switchable by ``config.game.evader_policy``; destinations on the belief
cells (0.4 m, linked like the planning graph), path lengths by Dijkstra over them.

* ``limit-cycle`` (the paper, section III.C and IV): once the nearest pursuer is within the
  danger distance the evader flees, going round the pursuers on limit cycles of radius
  r > r_s (the navigation layer, :mod:`agent.navigation.limit_cycle`), toward
  :func:`flee_target`; otherwise it walks (at 0.6 of its speed, re-planning every 3 s) to the
  same target, "the free space farthest from the pursuers". Ours (`algorithms.md` 2.5): the
  target is the cell farthest from the pursuers among those the evader reaches first (path
  length scaled by the speed ratio, with a margin), the far end of its Voronoi region; the
  farthest cell overall would often lie beyond the pursuers, and an evader walking there
  walked into them.
* ``static``: the evader stays where it starts.
* ``random`` (Vidal et al.'s random evader): wanders between random destinations, ignoring
  the pursuers.
* ``smart`` (ours, after Vidal et al.'s smart evader and Hespanha et al.'s one-step game):
  takes the pursuers' shared positions as a worst case, as if each saw all round to its camera
  range, and heads for :func:`smart_target`: a cell it reaches first and no pursuer sees,
  farthest from them; it re-plans every second, danger or not.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agent.estimation import belief as bel
from agent.estimation.belief import BeliefGrid
from agent.types import Point

FLEE_MARGIN_M = 1.0


def _distances(
    cells: BeliefGrid, me: Point, pursuers: list[Point]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Path length (m) from me, and from the nearest pursuer, to every cell (two searches,
    however many pursuers: the pursuers' is one multi-source search)."""
    return cells.distances_from([me])[0], cells.nearest_from(pursuers)[0]


def flee_target(
    cells: BeliefGrid, me: Point, pursuers: list[Point], speed_ratio: float, margin_m: float = FLEE_MARGIN_M
) -> Point:
    """Escape point: the cell farthest from the pursuers among those I reach first
    (``speed_ratio`` = evader speed / pursuer speed); if none, the farthest overall."""
    d_e, d_p = _distances(cells, me, pursuers)
    ok = np.isfinite(d_e) & np.isfinite(d_p)
    first = ok & (d_e / max(speed_ratio, 1e-3) + margin_m < d_p)
    score = np.where(first, d_p, -np.inf) if first.any() else np.where(ok, d_p, -np.inf)
    return cells.xy(int(np.argmax(score)))


def seen_by(cells: BeliefGrid, pursuers: list[Point], range_m: float) -> NDArray[np.bool_]:
    """Cells within ``range_m`` and line of sight of any pursuer, all round (worst case)."""
    seen = np.zeros(cells.n_nodes, dtype=bool)
    for x, y in pursuers:
        seen[bel.footprint(cells, x, y, 0.0, 2.0 * math.pi, range_m)] = True
    return seen


def smart_target(
    cells: BeliefGrid,
    me: Point,
    pursuers: list[Point],
    speed_ratio: float,
    camera_range_m: float,
    margin_m: float = FLEE_MARGIN_M,
) -> Point:
    """The cell farthest from the pursuers among those I reach first and none of them sees;
    without such a cell, the unseen cell farthest from them, then :func:`flee_target`'s."""
    d_e, d_p = _distances(cells, me, pursuers)
    ok = np.isfinite(d_e) & np.isfinite(d_p)
    hidden = ok & ~seen_by(cells, pursuers, camera_range_m)
    first = ok & (d_e / max(speed_ratio, 1e-3) + margin_m < d_p)
    for mask in (first & hidden, hidden, first, ok):
        if mask.any():
            return cells.xy(int(np.argmax(np.where(mask, d_p, -np.inf))))
    return me


def random_target(cells: BeliefGrid, rng: np.random.Generator) -> Point:
    """A uniformly random free cell."""
    return cells.xy(int(rng.integers(cells.n_nodes)))
