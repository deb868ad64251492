"""Explored fraction: how much of the building the team's map knows, scored by the world.

The truth is the world's own map: its free cells in the connected free region the robots
start in, so the outside of a building and sealed rooms do not count. Scanned building maps
leak: their outlines have gaps (AMROffice's and columbia's outsides are 4-connected to the
inside), so the region is taken at the robot's scale: free cells within ``radius + REACH_M`` of
a place a robot's centre can reach from the start poses (clearance >= radius, as the world's
physics), along a 4-connected path of free cells (no counting behind a thin wall). A robot
can go anywhere in it; a gap narrower than a robot seals.

The team map is the latest map every pursuer shared, merged as the agents merge them
(:func:`agent.estimation.map_merge.merge`) and thresholded as they threshold them (free =
log-odds below ``GridConfig.free_below``). The fraction is the share of the truth's free cells
whose centre lies in a team-map free cell: the two maps need not share a lattice, a resolution
or an extent.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.estimation import map_merge
from agent.estimation.occupancy import GridConfig, LogOddsGrid, to_occupancy_grid
from agent.maps.grid import OccupancyGrid
from agent.maps.regions import clearance_m
from agent.protocol.messages import MapUpdate

REACH_M = 0.15  # beyond the robot's radius: reaches into corners (needs > (sqrt(2) - 1) radius)


@dataclass(frozen=True, slots=True)
class FreeArea:
    """The world's free cells that count, as their centres (m, team frame)."""

    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]

    @property
    def cells(self) -> int:
        return len(self.x_m)


def _components_at(mask: NDArray[np.bool_], cells: list[tuple[int, int]]) -> NDArray[np.bool_]:
    """The 4-connected components of ``mask`` holding any of ``cells`` (others ignored)."""
    _n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=4)
    h, w = mask.shape
    keep = sorted({int(labels[r, c]) for r, c in cells if 0 <= r < h and 0 <= c < w and mask[r, c]})
    if not keep:
        return np.zeros_like(mask)
    return np.isin(labels, keep)


def reachable_free(
    grid: OccupancyGrid,
    starts: Iterable[tuple[float, float]],
    radius_m: float,
    clearance: NDArray[np.float32] | None = None,
) -> NDArray[np.bool_]:
    """Mask of the free cells of the region the robots start in (see the module notes).

    ``starts`` (m) are robot centres; ``clearance`` the world's clearance map (m, computed when
    not given). A start without room for a robot adds nothing."""
    cells = []
    for x, y in starts:
        row, col = grid.to_cell(x, y)
        cells.append((int(row), int(col)))
    clear = clearance if clearance is not None else clearance_m(grid, unknown_is_obstacle=False)
    centres = _components_at((clear >= radius_m) & grid.free(), cells)
    if not centres.any():
        return np.zeros(grid.shape, dtype=bool)
    reach_m = radius_m + REACH_M
    src = np.where(centres, 0, 255).astype(np.uint8)
    dist = np.asarray(cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE), dtype=np.float32)
    near = dist * grid.resolution_m <= reach_m
    # the same neighbourhood along free cells only (a 4-connected growth cannot cross a wall
    # line): enough steps for the city-block length of a straight path of reach_m
    free = grid.free().astype(np.uint8)
    grown = centres.astype(np.uint8)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    for _ in range(math.ceil(math.sqrt(2.0) * reach_m / grid.resolution_m) + 1):
        grown = np.asarray(cv2.dilate(grown, cross), dtype=np.uint8) & free
    return np.asarray(near & (grown > 0))


def free_area(
    grid: OccupancyGrid,
    starts: Iterable[tuple[float, float]],
    radius_m: float,
    clearance: NDArray[np.float32] | None = None,
) -> FreeArea:
    """The truth of :func:`explored_fraction`: the reachable free cells of the world map."""
    rows, cols = np.nonzero(reachable_free(grid, starts, radius_m, clearance))
    x, y = grid.cell_center(rows, cols)
    return FreeArea(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))


def team_free(grids: Sequence[LogOddsGrid], config: GridConfig | None = None) -> OccupancyGrid | None:
    """The team's trinary map from the pursuers' log-odds maps (None: no map yet).

    Maps at another resolution than the first cannot be merged cell by cell; they are left
    out (every mapper of a team uses one resolution)."""
    if not grids:
        return None
    res = grids[0].resolution_m
    same = [g for g in grids if np.isclose(g.resolution_m, res, rtol=1e-9)]
    return to_occupancy_grid(map_merge.merge(same, config), config)


def explored_fraction(truth: FreeArea, team: OccupancyGrid | None) -> float:
    """Share of ``truth``'s cells whose centre lies in a free cell of ``team`` (0 when empty)."""
    if team is None or truth.cells == 0:
        return 0.0
    row, col = team.to_cell(truth.x_m, truth.y_m)
    h, w = team.shape
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    known = team.free()[row[inside], col[inside]]
    return float(np.count_nonzero(known)) / truth.cells


class CoverageScorer:
    """The explored fraction of a game, computed lazily from the maps the pursuers share.

    ``update`` keeps the latest map of each sender; ``fraction`` merges and scores them only
    when a map arrived since the last score (the merge and the lookup cost a few ms to tens of
    ms on a building-sized map), otherwise it returns the last score."""

    def __init__(self, truth: FreeArea, config: GridConfig | None = None) -> None:
        self.truth = truth
        self.config = config or GridConfig()
        self.latest: dict[str, MapUpdate] = {}
        self.scores = 0  # how many times the team map was merged and scored (for tests)
        self._dirty = False
        self._fraction = 0.0

    def update(self, msg: MapUpdate) -> None:
        prev = self.latest.get(str(msg.sender))
        if prev is None or msg.stamp_s >= prev.stamp_s:
            self.latest[str(msg.sender)] = msg
            self._dirty = True

    def fraction(self) -> float:
        if self._dirty:
            grids = [map_merge.from_update(self.latest[k]) for k in sorted(self.latest)]
            self._fraction = explored_fraction(self.truth, team_free(grids, self.config))
            self._dirty = False
            self.scores += 1
        return self._fraction
