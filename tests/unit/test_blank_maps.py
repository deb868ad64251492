"""Planning and searching on a map being built: the team map's structure, frontiers, the
belief carried across rebuilds, and the mapper that keeps thin walls."""

from __future__ import annotations

import itertools
import math

import numpy as np
from test_scan_lines import raycast

from agent.config import load_config
from agent.core import mapping
from agent.estimation import belief as bel
from agent.estimation.occupancy import GridConfig, LogOddsGrid, build_grid, to_occupancy_grid
from agent.maps.frontiers import frontiers
from agent.maps.grid import OCCUPIED
from agent.maps.regions import clearance_m

CFG = load_config(None)
RES = 0.05


def team_map(known_free: list[tuple[float, float, float, float]],
             walls: list[tuple[float, float, float, float]], size_m: float = 12.0) -> LogOddsGrid:
    """A log-odds map, unknown except the given boxes (x0, y0, x1, y1 in m): free, then walls."""
    n = round(size_m / RES)
    data = np.zeros((n, n), dtype=np.float32)
    for value, boxes in ((-4.0, known_free), (4.0, walls)):
        for x0, y0, x1, y1 in boxes:
            data[round(y0 / RES):round(y1 / RES), round(x0 / RES):round(x1 / RES)] = value
    data.flags.writeable = False
    return LogOddsGrid(data, RES, 0.0, 0.0)


# a wall across the middle (x = 6 m) with two doors, one at y = 3 m and one at y = 9 m
WALL = [(5.95, 0.0, 6.05, 2.4), (5.95, 3.6, 6.05, 8.4), (5.95, 9.6, 6.05, 12.0)]
CLOSED_LOW_DOOR = [(5.95, 2.4, 6.05, 3.6)]


def path_distance_to(path: tuple[tuple[float, float], ...], start: tuple[float, float],
                     occupied: np.ndarray) -> float:
    """Least distance (m) from the polyline start-path to an occupied fine cell."""
    rows, cols = np.nonzero(occupied)
    walls = np.column_stack(((cols + 0.5) * RES, (rows + 0.5) * RES))
    pts = np.asarray((start, *path))
    samples = np.concatenate([np.linspace(a, b, 20) for a, b in itertools.pairwise(pts)])
    d = np.hypot(samples[:, None, 0] - walls[None, :, 0], samples[:, None, 1] - walls[None, :, 1])
    return float(d.min())


def test_paths_cross_unknown_space_but_never_a_known_wall() -> None:
    """Unknown space is traversable (the goal lies in it), known walls never are: the path from
    the known room to the unknown far side goes through a door, at least a robot radius from
    every occupied cell."""
    grid = team_map([(0.5, 0.5, 5.9, 11.5)], WALL)
    known = mapping.build(grid, CFG, [(3.0, 6.0)], 0.0)
    path = known.planner.plan((3.0, 6.0), (9.0, 6.0))
    assert path and math.dist(path[-1], (9.0, 6.0)) < 0.3
    occupied = to_occupancy_grid(grid).data == OCCUPIED
    assert path_distance_to(path, (3.0, 6.0), occupied) > CFG.robot.radius_m
    assert any(abs(y - 3.0) < 0.7 or abs(y - 9.0) < 0.7 for x, y in path if abs(x - 6.0) < 0.2)


def test_a_door_seen_closed_is_planned_around() -> None:
    """The nearer door is taken while it is unknown; once the team map shows it closed, the
    rebuilt planner goes through the other one."""
    start, goal = (3.0, 2.0), (9.0, 2.0)
    before = mapping.build(team_map([(0.5, 0.5, 5.9, 11.5)], WALL), CFG, [start], 0.0)
    low = before.planner.plan(start, goal)
    assert max(y for _, y in low) < 4.0  # through the door at y = 3
    after_map = team_map([(0.5, 0.5, 5.9, 11.5)], WALL + CLOSED_LOW_DOOR)
    after = mapping.build(after_map, CFG, [start], 1.0)
    high = after.planner.plan(start, goal)
    assert high and max(y for _, y in high) > 8.5  # round through the door at y = 9
    occupied = to_occupancy_grid(after_map).data == OCCUPIED
    assert path_distance_to(high, start, occupied) > CFG.robot.radius_m


def test_frontiers_lie_between_known_free_and_unknown_space_not_along_walls() -> None:
    """A known room open to the east: a frontier along its open side, none along its walls
    (behind which the space is as unknown)."""
    grid = team_map([(1.0, 1.0, 7.0, 7.0)], [(0.9, 0.9, 7.0, 1.0), (0.9, 7.0, 7.0, 7.1),
                                               (0.9, 0.9, 1.0, 7.1)])
    known = mapping.build(grid, CFG, [(4.0, 4.0)], 0.0)
    found = frontiers(known.planner)
    assert found.count >= 1
    pts = found.points(known.planner)
    assert np.all(np.abs(pts[:, 0] - 7.0) < 0.45)  # only the open east side
    assert pts[:, 1].min() > 1.0 and pts[:, 1].max() < 7.0


def test_belief_carried_to_a_rebuilt_grid_keeps_known_cells_and_spreads_to_new_ones() -> None:
    """Cells in both grids keep their mass (relative), cells that became walls lose it, cells
    that joined get the mean mass; the total is one."""
    small = mapping.build(team_map([(3.0, 3.0, 9.0, 9.0)], [], size_m=12.0), CFG, [(6.0, 6.0)], 0.0)
    # a wall is found across the west half; the map's extent stays the same
    walled = mapping.build(team_map([(3.0, 3.0, 9.0, 9.0)], [(4.0, 0.0, 4.1, 12.0)]), CFG, [(6.0, 6.0)], 1.0)
    old = small.cells
    p = np.zeros(old.n_nodes)
    hot = old.node_at(7.0, 7.0)
    p[hot] = 0.5
    p[old.node_at(4.05, 6.0)] = 0.25  # in the wall-to-be
    p[p == 0.0] = 0.25 / (old.n_nodes - 2)
    q = bel.transfer(old, walled.cells, p)
    new = walled.cells
    assert math.isclose(float(q.sum()), 1.0)
    assert new.node_of_cell.ravel()[old.cell_of_node[hot]] >= 0
    # the hot cell keeps the largest mass; the wall's mass went away (renormalised)
    assert int(np.argmax(q)) == new.node_at(7.0, 7.0)
    assert q.max() > 0.5


def test_belief_transfer_across_a_grown_extent_is_exact_for_kept_cells() -> None:
    """A map that grew to the west and south (origins on the lattice): every old cell lands on
    the same place, so a belief made of kept cells is carried unchanged."""
    g1 = team_map([(2.0, 2.0, 6.0, 6.0)], [], size_m=8.0)
    pad = round(2.4 / RES)
    data = np.pad(g1.logodds, ((pad, 0), (pad, 0)))
    data.flags.writeable = False
    g2 = LogOddsGrid(data, RES, -2.4, -2.4)
    a = mapping.build(g1, CFG, [(4.0, 4.0)], 0.0)
    b = mapping.build(g2, CFG, [(4.0, 4.0)], 1.0)
    rng = np.random.default_rng(0)
    p = rng.random(a.cells.n_nodes)
    p /= p.sum()
    q = bel.transfer(a.cells, b.cells, p)
    xs, ys = a.cells.node_x_m, a.cells.node_y_m
    # the old cells' mass, in the same order, is a constant share of the carried belief
    idx = [b.cells.node_at(x, y) for x, y in zip(xs, ys, strict=True)]
    ratio = q[idx] / p
    assert np.allclose(ratio, ratio[0], rtol=1e-9)


def test_unknown_space_hides_the_evader_from_the_camera() -> None:
    """On a map being built the camera's footprint stops at unknown space: a miss clears only
    space the laser has seen."""
    grid = team_map([(1.0, 1.0, 5.0, 11.0)], [])
    known = mapping.build(grid, CFG, [(3.0, 6.0)], 0.0)
    seen = bel.footprint(known.cells, 3.0, 6.0, 0.0, math.radians(60.0), 8.0)
    assert len(seen) > 0
    assert known.cells.node_x_m[seen].max() < 5.5


def test_the_mapper_keeps_a_thin_wall_seen_edge_on() -> None:
    """A one-cell wall seen end-on from many poses stays a wall: the wedge between a beam that
    hits its end and one that passes it no longer sweeps the cells behind."""
    y = 5.025  # a thin wall through the middle of cell row 100
    world = np.array([[0.0, 0.0, 10.0, 0.0], [10.0, 0.0, 10.0, 10.0], [10.0, 10.0, 0.0, 10.0],
                      [0.0, 10.0, 0.0, 0.0], [2.0, y, 8.0, y]])
    poses = np.array([[1.0 + 0.25 * k, 5.0 + (0.3 if k % 2 else -0.3), 0.0] for k in range(30)])
    scans = [raycast(world, tuple(p), beams=181) for p in poses]
    grid = to_occupancy_grid(build_grid(scans, poses, GridConfig(resolution_m=RES)))
    r, c = grid.to_cell(np.array([2.05 + 0.1 * k for k in range(59)]), np.full(59, y))
    assert np.mean(grid.data[r, c] == OCCUPIED) > 0.8
    clear = clearance_m(grid, unknown_is_obstacle=False)
    assert float(clear[r, c].max()) < 0.2  # nowhere along the wall is open
