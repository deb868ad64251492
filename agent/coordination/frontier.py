"""The nearest-frontier baseline (``--policy frontier``): exploration as explore_lite does it.

While the evader is unseen, each pursuer (in id order) drives to the nearest frontier of the
team map (path length on the planning graph, :mod:`agent.maps.frontiers`) that no pursuer
before it has claimed; a frontier is claimed by the pursuer heading for it. Frontier cells
nearer than :data:`MIN_GOAL_M` are skipped (the robot stands on them: its laser is about to
clear them). With every frontier claimed a pursuer takes the nearest one anyway; with none
left (the map is closed) the pursuers fall back to global-max on the belief. While the evader
is tracked every pursuer heads straight for its estimate (straight pursuit). Every pursuer
runs this on the same inputs and takes its own row, as with the other policies.
"""

from __future__ import annotations

import numpy as np

from agent.maps.frontiers import Frontiers
from agent.maps.planning import PlanningGrid
from agent.types import Point, RobotId

MIN_GOAL_M = 1.0  # frontier cells nearer than this are under the robot's own laser


def frontier_targets(
    planner: PlanningGrid, found: Frontiers, team: dict[RobotId, Point]
) -> dict[RobotId, Point] | None:
    """Each pursuer's frontier cell (None when the map has no frontier left)."""
    if found.count == 0:
        return None
    claimed: set[int] = set()
    targets: dict[RobotId, Point] = {}
    xs, ys = planner.node_xy(found.nodes)
    for rid in sorted(team):
        raw = planner.distances_from([team[rid]])[found.nodes]  # one Dijkstra per pursuer
        d = np.where(raw < MIN_GOAL_M, np.inf, raw)
        free = np.where(np.isin(found.label, list(claimed)), np.inf, d)
        pick = free if np.isfinite(free).any() else d
        if not np.isfinite(pick).any():
            pick = raw
            if not np.isfinite(pick).any():
                continue
        k = int(np.argmin(pick))
        claimed.add(int(found.label[k]))
        targets[rid] = (float(xs[k]), float(ys[k]))
    return targets if len(targets) == len(team) else None
