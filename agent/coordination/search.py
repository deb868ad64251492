"""Sweep search before the evader is seen: waypoints that cover the free space, split
between the pursuers.

Ours (the paper's search is the belief-driven global-max of a later stage): waypoints are
the reachable cells nearest to the centres of a ``spacing_m`` lattice; a tour through them
(nearest neighbour on path length) is cut into one contiguous stretch per pursuer, handed
out in id order, so every pursuer computes the same split from the same team. A waypoint
counts as covered for ``revisit_s`` after anyone reached it (the evader moves, so the sweep
repeats).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra

from agent.coordination.navigation import PlanningGrid, Point


@dataclass(frozen=True, slots=True)
class SearchPlan:
    """Waypoints (team frame, m) in tour order and their pairwise path lengths (m)."""

    waypoints: tuple[Point, ...]
    distances: NDArray[np.float64]


def build_search_plan(planner: PlanningGrid, spacing_m: float) -> SearchPlan:
    """Lattice waypoints over the reachable region, ordered as a nearest-neighbour tour."""
    step = max(1, round(spacing_m / planner.resolution_m))
    reach = planner.reachable
    h, w = reach.shape
    rows, cols = np.nonzero(reach)
    nodes: list[int] = []
    for r0 in range(0, h, step):
        for c0 in range(0, w, step):
            inside = (rows >= r0) & (rows < r0 + step) & (cols >= c0) & (cols < c0 + step)
            if inside.sum() < 0.25 * step * step:
                continue
            rr, cc = rows[inside], cols[inside]
            # prefer the most open cell near the block centre (see more, hug walls less)
            score = planner.clearance[rr, cc] - 0.3 * np.hypot(
                rr - (r0 + step / 2), cc - (c0 + step / 2)
            ) * planner.resolution_m
            k = int(np.argmax(score))
            nodes.append(int(planner.node_of_cell[rr[k], cc[k]]))
    if not nodes:
        raise ValueError("map has no reachable free space to search")
    dist = np.asarray(dijkstra(planner.graph, directed=True, indices=nodes))[:, nodes]
    order = [0]
    left = set(range(1, len(nodes)))
    while left:
        here = order[-1]
        nxt = min(left, key=lambda j: (dist[here, j], j))
        order.append(nxt)
        left.remove(nxt)
    xs, ys = planner.node_xy(np.asarray(nodes, dtype=np.int64)[order])
    pts = tuple(zip(xs.tolist(), ys.tolist(), strict=True))
    return SearchPlan(pts, dist[np.ix_(order, order)])


def my_stretch(plan: SearchPlan, n_team: int, my_rank: int) -> tuple[int, ...]:
    """Indices of the waypoints of the ``my_rank``-th of ``n_team`` pursuers (tour order)."""
    n = len(plan.waypoints)
    bounds = np.linspace(0, n, n_team + 1).round().astype(int)
    return tuple(range(bounds[my_rank], bounds[my_rank + 1]))


def next_waypoint(
    plan: SearchPlan,
    mine: tuple[int, ...],
    covered: frozenset[int],
    here: int | None,
) -> int | None:
    """The next uncovered waypoint of my stretch in tour order, else the nearest uncovered
    one of anyone's, else None (everything covered)."""
    for i in mine:
        if i not in covered:
            return i
    rest = [i for i in range(len(plan.waypoints)) if i not in covered]
    if not rest:
        return None
    if here is None:
        return rest[0]
    return min(rest, key=lambda j: (plan.distances[here, j], j))
