"""Frontiers of a map being built: where known free space meets unexplored space.

A frontier cell is a reachable planning cell whose centre is known free and that has an
unknown neighbour (8-connected) the robots can reach; frontier cells that touch form one
frontier, and frontiers smaller than ``min_cells`` (sensor noise at a wall's end, the gap
between two beams) are dropped, as explore_lite drops frontiers below its minimum size.
Pure numpy/OpenCV on the coarse planning grid (a few thousand cells: well under a ms).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.maps.planning import PlanningGrid
from agent.types import Point

MIN_FRONTIER_CELLS = 3  # 0.6 m of frontier at the 0.2 m planning resolution


@dataclass(frozen=True, slots=True)
class Frontiers:
    """The frontiers of one planning grid: ``nodes`` the planning-graph nodes on a frontier,
    ``label`` which frontier each belongs to (0..n-1), ``sizes`` the cells per frontier and
    ``centres`` the mean position of each (m)."""

    nodes: NDArray[np.int64]
    label: NDArray[np.int64]
    sizes: NDArray[np.int64]
    centres: tuple[Point, ...]

    @property
    def count(self) -> int:
        return len(self.sizes)

    def points(self, planner: PlanningGrid) -> NDArray[np.float64]:
        """Frontier cell centres (N, 2), m."""
        x, y = planner.node_xy(self.nodes)
        return np.column_stack((x, y))


NO_FRONTIERS = Frontiers(
    np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), ()
)


def frontiers(planner: PlanningGrid, min_cells: int = MIN_FRONTIER_CELLS) -> Frontiers:
    """The frontiers of ``planner`` (none when it was built on a known map)."""
    if planner.unknown is None:
        return NO_FRONTIERS
    reach = planner.reachable
    open_unknown = (planner.unknown & reach).astype(np.uint8)
    known_free = reach & ~planner.unknown
    near_unknown = cv2.dilate(open_unknown, np.ones((3, 3), np.uint8)).astype(bool)
    mask = (known_free & near_unknown).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return NO_FRONTIERS
    big = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_cells) + 1
    if len(big) == 0:
        return NO_FRONTIERS
    relabel = np.full(n, -1, dtype=np.int64)
    relabel[big] = np.arange(len(big))
    flat = relabel[labels.ravel()]
    cells = np.flatnonzero(flat >= 0)
    nodes = planner.node_of_cell.ravel()[cells]
    label = flat[cells]
    x, y = planner.node_xy(nodes)
    sizes = np.bincount(label, minlength=len(big))
    cx = np.bincount(label, weights=x, minlength=len(big)) / sizes
    cy = np.bincount(label, weights=y, minlength=len(big)) / sizes
    centres = tuple(zip(cx.tolist(), cy.tolist(), strict=True))
    return Frontiers(nodes.astype(np.int64), label, sizes.astype(np.int64), centres)
