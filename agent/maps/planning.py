"""The planning graph of a known map: shortest paths on the inflated map.

The planner works on a coarse grid (``planning_resolution_m``, 0.2 m by default) whose cells
are traversable when their centre has at least ``radius + margin`` clearance on the fine map.
Edges are 8-connected and weighted by length times a clearance penalty, so paths keep to the
middle of corridors and doors; cells with less than ``radius + margin`` clearance (kept so a
robot pushed near a wall can plan its way out) cost ``SOFT_PENALTY`` times more. Shortest
paths come from ``scipy.sparse.csgraph.dijkstra`` (compiled, a few ms on a building), not a
Python A*. The belief cells (``agent.estimation.belief``) are built on this graph too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import binary_dilation, distance_transform_edt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from agent.maps.grid import UNKNOWN, OccupancyGrid
from agent.maps.regions import clearance_m, component_at, largest_interior_component
from agent.types import Point

_DETOUR_M = 1000.0  # cost of entering an avoided disc: only when there is no way round
SOFT_PENALTY = 6.0  # extra cost factor of cells closer to a wall than radius + margin


@dataclass(frozen=True, slots=True)
class PlanningGrid:
    """The coarse traversability graph of a known map (built once per map and robot size)."""

    resolution_m: float
    origin_x_m: float
    origin_y_m: float
    traversable: NDArray[np.bool_]
    reachable: NDArray[np.bool_]
    clearance: NDArray[np.float32]
    node_of_cell: NDArray[np.int64]
    cell_of_node: NDArray[np.int64]
    nearest_cell: NDArray[np.int64]
    graph: csr_matrix
    node_x_m: NDArray[np.float64]
    node_y_m: NDArray[np.float64]
    unknown: NDArray[np.bool_] | None = None  # cells whose centre is unknown (a map being built)

    @property
    def shape(self) -> tuple[int, int]:
        return self.traversable.shape

    def node_at(self, x_m: float, y_m: float) -> int:
        """The graph node of the reachable cell nearest to a point (points off the map clamp)."""
        h, w = self.shape
        r = min(max(int((y_m - self.origin_y_m) / self.resolution_m), 0), h - 1)
        c = min(max(int((x_m - self.origin_x_m) / self.resolution_m), 0), w - 1)
        return int(self.node_of_cell[self.nearest_cell[0, r, c], self.nearest_cell[1, r, c]])

    def node_xy(self, nodes: NDArray[np.int64] | int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centres (m) of graph nodes."""
        return self.node_x_m[nodes], self.node_y_m[nodes]

    @property
    def n_nodes(self) -> int:
        return len(self.cell_of_node)

    def distances_from(self, points: list[Point]) -> NDArray[np.float64]:
        """Path length (m) from the nearest of ``points`` to every node (inf if unreachable)."""
        nodes = sorted({self.node_at(x, y) for x, y in points})
        d = dijkstra(self.graph, directed=True, indices=nodes, min_only=True)
        return np.asarray(d, dtype=np.float64)

    def plan(
        self, start: Point, goal: Point, avoid: tuple[tuple[float, float, float], ...] = ()
    ) -> tuple[Point, ...]:
        """Waypoints from start to goal (goal snapped to the nearest reachable cell).

        ``avoid`` holds discs (x, y, radius in m), typically other robots, that the path must
        go around; the start and goal cells are never blocked. Returns an empty tuple when
        the goal is not connected to the start.
        """
        s, g = self.node_at(*start), self.node_at(*goal)
        if s == g:
            return (goal,)
        graph = self.graph
        if avoid:
            xs, ys = self.node_x_m, self.node_y_m
            blocked = np.zeros(len(xs), dtype=bool)
            for ax, ay, ar in avoid:
                blocked |= (xs - ax) ** 2 + (ys - ay) ** 2 < ar * ar
            blocked[[s, g]] = False
            graph = self.graph.copy()
            graph.data = graph.data + _DETOUR_M * blocked[graph.indices]
        # search near the start first (most paths cost less than 8x the straight distance),
        # the whole graph if that was not enough
        limit = 8.0 * math.dist(start, goal) + 5.0
        _, pred = dijkstra(graph, directed=True, indices=s, return_predecessors=True, limit=limit)
        if pred[g] < 0:
            _, pred = dijkstra(graph, directed=True, indices=s, return_predecessors=True)
        if pred[g] < 0:
            return ()
        nodes = [g]
        while nodes[-1] != s:
            nodes.append(int(pred[nodes[-1]]))
        xs, ys = self.node_xy(np.asarray(nodes[::-1][1:], dtype=np.int64))
        pts = list(zip(xs.tolist(), ys.tolist(), strict=True))
        gx, gy = self.node_xy(g)
        if math.hypot(goal[0] - float(gx), goal[1] - float(gy)) < self.resolution_m:
            pts[-1] = goal
        return tuple(pts)

    def clearance_at(self, x_m: float, y_m: float) -> float:
        """Distance (m) from the centre of the cell holding a point to the nearest obstacle
        (0 off the grid)."""
        h, w = self.shape
        r = int((y_m - self.origin_y_m) / self.resolution_m)
        c = int((x_m - self.origin_x_m) / self.resolution_m)
        return float(self.clearance[r, c]) if 0 <= r < h and 0 <= c < w else 0.0

    def segment_clear(self, a: Point, b: Point) -> bool:
        """True when every sample (half a cell apart) along a-b lies on a traversable cell."""
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        n = int(length / (0.5 * self.resolution_m)) + 2
        t = np.arange(n) * (1.0 / (n - 1))
        col = ((a[0] - self.origin_x_m) + (b[0] - a[0]) * t) * (1.0 / self.resolution_m)
        row = ((a[1] - self.origin_y_m) + (b[1] - a[1]) * t) * (1.0 / self.resolution_m)
        h, w = self.shape
        if min(col[0], col[-1], row[0], row[-1]) < 0:
            return False
        if max(col[0], col[-1]) >= w or max(row[0], row[-1]) >= h:
            return False
        return bool(self.traversable[row.astype(np.intp), col.astype(np.intp)].all())


SEED_REACH_CELLS = 4  # a seed closer to a wall than radius + margin grows from a cell this near


def _nearest_set(mask: NDArray[np.bool_], row: int, col: int) -> tuple[int, int]:
    """(row, col) itself when set in ``mask``, else the nearest set cell within
    :data:`SEED_REACH_CELLS` (a robot standing close to a wall is still in the building's
    open space); (row, col) when none is."""
    h, w = mask.shape
    if not (0 <= row < h and 0 <= col < w) or mask[row, col]:
        return row, col
    k = SEED_REACH_CELLS
    r0, c0 = max(0, row - k), max(0, col - k)
    win = mask[r0 : row + k + 1, c0 : col + k + 1]
    rr, cc = np.nonzero(win)
    if len(rr) == 0:
        return row, col
    i = int(np.argmin((rr + r0 - row) ** 2 + (cc + c0 - col) ** 2))
    return int(rr[i] + r0), int(cc[i] + c0)


_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
"""The 8 neighbours in row-major order: a node's neighbours come out sorted by node index."""


def _block_mean(mask: NDArray[np.bool_], step: int) -> NDArray[np.float32]:
    """The fraction of set cells in each ``step`` x ``step`` block (OpenCV's area resampling:
    exact for 0/1 values, one pass instead of a strided numpy reduction)."""
    h, w = mask.shape[0] // step, mask.shape[1] // step
    return np.asarray(cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA))


def _grid_graph(
    reach: NDArray[np.bool_], node_of_cell: NDArray[np.int64], penalty: NDArray[np.float64], res: float
) -> csr_matrix:
    """The 8-connected graph of the ``reach`` cells (numbered by ``node_of_cell``): an edge's
    cost is its length times the mean of its two cells' ``penalty``; symmetric, so queries can
    run directed (scipy symmetrises on every undirected call). Built straight in CSR form:
    row-major neighbours are already in index order, so nothing is sorted."""
    w = reach.shape[1]
    # node numbers and penalties on a grid padded by one unreachable cell: a neighbour is an
    # offset in the flat array, gathered for every node at once
    nodes = np.pad(node_of_cell, 1, constant_values=-1).ravel()
    pen = np.pad(penalty, 1).ravel()
    at = np.flatnonzero(nodes >= 0)
    offsets = np.array([dr * (w + 2) + dc for dr, dc in _NEIGHBOURS])
    lengths = np.array([res * math.hypot(dr, dc) * 0.5 for dr, dc in _NEIGHBOURS])
    there = at[:, None] + offsets[None, :]
    nbr = nodes[there]
    ok = nbr >= 0
    wt = lengths[None, :] * (pen[at][:, None] + pen[there])
    indptr = np.concatenate(([0], np.cumsum(ok.sum(axis=1))))
    n = len(at)
    return csr_matrix((wt[ok], nbr[ok], indptr), shape=(n, n))


def build_planning_grid(
    grid: OccupancyGrid,
    robot_radius_m: float,
    margin_m: float,
    resolution_m: float,
    seeds: list[Point] | None = None,
    unknown_cost: float | None = None,
) -> PlanningGrid:
    """Coarse traversability graph of ``grid`` for a robot of ``robot_radius_m``.

    ``seeds`` are points known to be inside the operating area (robot start poses); the
    reachable region is the component holding them, or else the largest interior component.
    ``unknown_cost`` (a map being built): unknown cells are traversable, their edges cost this
    factor more, so paths keep to known free space where it is not much longer and lead into
    unexplored space where it is; only occupied cells are obstacles. None (a known map):
    unknown cells are obstacles.
    """
    fine_clear = clearance_m(grid, unknown_is_obstacle=unknown_cost is None)
    step = max(1, round(resolution_m / grid.resolution_m))
    res = step * grid.resolution_m
    h, w = fine_clear.shape[0] // step, fine_clear.shape[1] // step
    centre = fine_clear[step // 2 :: step, step // 2 :: step][:h, :w]
    clear = np.ascontiguousarray(centre, dtype=np.float32)
    trav = clear > (robot_radius_m + margin_m)
    # a robot already close to a wall must still be able to plan its way out
    soft = clear > robot_radius_m
    # on a map being built, the reachable region grows through every cell the robot fits in
    # (clearance > radius, at the soft cost): a scanned door frame is a cell narrower on each
    # side than the true one, and a 0.6-0.7 m passage would otherwise close
    grow = soft if unknown_cost is not None else trav
    reach = largest_interior_component(grow)
    if seeds:
        comps = [
            component_at(grow, *_nearest_set(grow, int((y - grid.origin_y_m) / res),
                                             int((x - grid.origin_x_m) / res)))
            for x, y in seeds
        ]
        seeded = np.logical_or.reduce(comps)
        if seeded.any():
            reach = seeded
    # cells with only soft clearance that touch the reachable set are usable too
    reach = reach | (soft & binary_dilation(reach, iterations=2))
    node_of_cell = np.full((h, w), -1, dtype=np.int64)
    cells = np.flatnonzero(reach.ravel())
    node_of_cell.ravel()[cells] = np.arange(len(cells))
    penalty = 1.0 + 2.0 * np.clip(1.0 - clear / 1.0, 0.0, 1.0) + SOFT_PENALTY * ~trav
    unknown = None
    if unknown_cost is not None:
        # a cell is unknown when most of it is and no wall is in it: a thin wall seen from one
        # side leaves the cells it runs through half unknown, and those are walls, not frontiers
        fine = grid.data[: h * step, : w * step]
        unknown = (_block_mean(fine == UNKNOWN, step) >= 0.5) & (_block_mean(fine >= 50, step) == 0.0)
        penalty = penalty * np.where(unknown, unknown_cost, 1.0)
    graph = _grid_graph(reach, node_of_cell, penalty, res)
    _, idx = distance_transform_edt(~reach, return_indices=True)
    return PlanningGrid(
        res, grid.origin_x_m, grid.origin_y_m, trav & reach, reach, clear,
        node_of_cell, cells, np.asarray(idx, dtype=np.int64), graph,
        grid.origin_x_m + (cells % w + 0.5) * res,
        grid.origin_y_m + (cells // w + 0.5) * res,
        unknown,
    )
