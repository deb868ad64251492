"""Cutting off a fleeing evader (ours; the paper does not say what the pursuers other than the
one heading for C do).

A tail chase closes at v_p - v_e (0.1 m/s with the default speeds), so a lone chaser catches a
fleeing evader only in a dead end. The other pursuers do better by getting ahead of it on its
way out. The pursuers take a rational evader running from the chaser (the pursuer nearest
it): it heads for its *escape point* E, the cell it reaches before the chaser (path length
scaled by the speed ratio, with a margin) that lies farthest from it, i.e. the far end of its
Voronoi region on path length (`algorithms.md` 2.5). The *escape route* is the set of cells
on its shortest paths to E. Another pursuer intercepts at the route cell nearest the evader
that it reaches first (with a margin) and waits there, so the chaser drives the evader onto
it; when it cannot get ahead anywhere on the route (it comes from the chaser's side, or E
is a dead end it cannot reach first), it has no interception point and closes in on C.

Path lengths are Dijkstra over the belief cells (0.4 m, linked as the planning graph), two
single-source runs per decision (the evader's and E's) on top of the pursuers' own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.estimation.belief import BeliefGrid
from agent.types import Point

ESCAPE_MARGIN_M = 1.0  # the evader reaches E at least this much (evader path length) earlier
ROUTE_SLACK_M = 0.6  # route cells: on a shortest evader->E path within this slack
INTERCEPT_MARGIN_M = 0.5  # the pursuer gets to its interception cell this much earlier


@dataclass(frozen=True, slots=True)
class Escape:
    """The evader's escape point and route as the pursuers predict them."""

    node: int
    d_evader: NDArray[np.float64]
    route: NDArray[np.bool_]


def escape(
    bg: BeliefGrid, evader: Point, d_pursuers: NDArray[np.float64], speed_ratio: float
) -> Escape | None:
    """The escape point E and route of an evader at ``evader`` running from the pursuers whose
    path lengths (m, one row each) to every cell are ``d_pursuers``; ``speed_ratio`` =
    v_e / v_p. None when the evader reaches no cell first (it is cornered)."""
    d_e = bg.distances_from([evader])[0]
    d_p = d_pursuers.min(axis=0) if len(d_pursuers) else np.full(bg.n_nodes, np.inf)
    first = np.isfinite(d_e) & np.isfinite(d_p) & (d_e / max(speed_ratio, 1e-3) + ESCAPE_MARGIN_M < d_p)
    if not first.any():
        return None
    node = int(np.argmax(np.where(first, d_p, -np.inf)))
    d_x = bg.distances_from([bg.xy(node)])[0]
    route = np.isfinite(d_x) & (d_e + d_x <= d_e[node] + ROUTE_SLACK_M)
    return Escape(node, d_e, route)


def intercept(esc: Escape, d_pursuer: NDArray[np.float64], speed_ratio: float) -> int | None:
    """The route cell nearest the evader that a pursuer with path lengths ``d_pursuer`` (m)
    reaches before the evader, or None."""
    ahead = esc.route & (d_pursuer * speed_ratio + INTERCEPT_MARGIN_M < esc.d_evader)
    if not ahead.any():
        return None
    return int(np.argmin(np.where(ahead, esc.d_evader, np.inf)))
