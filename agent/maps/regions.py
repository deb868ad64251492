"""Which free cells a robot can actually use: inflation and reachability.

Laser-scanned building maps are free everywhere that is not a wall, outside the building
included. A robot of radius r can use a cell only if no obstacle lies within r of it, and
only if that cell is connected to where the robots are. Both are computed with OpenCV's
distance transform and connected components (far faster than Python flood fills).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.maps.grid import OccupancyGrid


def clearance_m(grid: OccupancyGrid, unknown_is_obstacle: bool = True) -> NDArray[np.float32]:
    """Distance (m) from each cell centre to the nearest obstacle cell."""
    blocked = grid.data != 0 if unknown_is_obstacle else grid.occupied()
    src = np.where(blocked, 0, 255).astype(np.uint8)
    dist = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.asarray(dist, dtype=np.float32) * np.float32(grid.resolution_m)


def traversable(grid: OccupancyGrid, radius_m: float) -> NDArray[np.bool_]:
    """Cells whose centre is more than ``radius_m`` from any obstacle or unknown cell."""
    return clearance_m(grid) > radius_m


def component_at(mask: NDArray[np.bool_], row: int, col: int) -> NDArray[np.bool_]:
    """The 8-connected component of ``mask`` containing (row, col); empty if it is not set."""
    _n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if not (0 <= row < mask.shape[0] and 0 <= col < mask.shape[1]) or not mask[row, col]:
        return np.zeros_like(mask)
    return np.asarray(labels == labels[row, col])


def largest_interior_component(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The largest 8-connected component of ``mask`` that does not touch the grid border.

    The border-touching component is the outside of the building in a scanned map. If every
    component touches the border (a map cropped tight), the largest one is returned.
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask)
    border = set(np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])))
    areas = stats[:, cv2.CC_STAT_AREA].copy()
    areas[0] = -1
    interior = [i for i in range(1, n) if i not in border]
    best = max(interior, key=lambda i: areas[i]) if interior else int(np.argmax(areas))
    return np.asarray(labels == best)
