"""The evader's first policy: flee from the pursuers once the nearest is within the danger
distance (the paper, section IV), toward the free space farthest from them.

Ours: among reachable cells the evader can reach before any pursuer (path length scaled by
the speed ratio, with a safety margin), pick the one farthest from the pursuers; if there is
none, the one farthest from the pursuers overall.
"""

from __future__ import annotations

import numpy as np

from agent.coordination.navigation import PlanningGrid, Point


def flee_target(
    planner: PlanningGrid,
    me: Point,
    pursuers: list[Point],
    speed_ratio: float,
    margin_m: float = 1.0,
) -> Point:
    """Escape point (team frame, m). ``speed_ratio`` = evader speed / pursuer speed."""
    d_p = planner.distances_from(pursuers)
    d_e = planner.distances_from([me])
    ok = np.isfinite(d_e) & np.isfinite(d_p)
    first = ok & (d_e / max(speed_ratio, 1e-3) + margin_m < d_p)
    score = np.where(first, d_p, -np.inf) if first.any() else np.where(ok, d_p, -np.inf)
    best = int(np.argmax(score))
    x, y = planner.node_xy(best)
    return float(x), float(y)
