"""The map the agent plans and searches on: the one it was given, or the team map it builds.

With a prior map (``--prior-map``, or the evader, which knows its building) the planning
graph and the belief cells are built once. Without one (the paper's scenario: every pursuer
"at a different position with a blank map") they are rebuilt from the team map as it grows:

* **Mapping whatever the pose source**: with SLAM the filter's own grid, otherwise the scans
  integrated at the pose the agent has (odometry or ground truth), the returns of known robots
  masked in both cases; every pursuer shares its map (:func:`agent.core.fold.map_due`).
* **The team map** is this pursuer's live map merged with the latest map each teammate shared
  (log-odds summed per cell, :mod:`agent.estimation.map_merge`), padded to the belief cells'
  lattice (origin on multiples of :data:`agent.estimation.belief.CELL_M`), so every rebuild
  and every teammate's structure puts the cells in the same places.
* **Planning on a growing map**: occupied cells are walls as on a known map; unknown cells are
  traversable at :attr:`MapConfig.unknown_cost` times the cost, so paths lead into unexplored
  space; a path is re-planned at once on every rebuild, so one through a wall just seen (a
  door that turned out closed) is dropped within :attr:`MapConfig.rebuild_s`.
* **Belief over known and unknown space** (eq. 3-5 with the map being estimated): the cells
  are the free and unknown space the team can reach; unknown space is opaque to the camera
  (only space the laser has seen can be seen empty); on a rebuild the belief is carried over
  by :func:`agent.estimation.belief.transfer` (cells that became walls or were cut off lose
  their mass, unexplored cells the map now reaches get the mean mass).

A rebuild costs 5-25 ms (planning graph, belief cells; measured in the platform benchmark),
so it runs at most every ``rebuild_s`` and only when some map changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from agent.config import Config
from agent.estimation import belief as bel
from agent.estimation import map_merge
from agent.estimation.belief import Belief, BeliefGrid
from agent.estimation.occupancy import GridConfig, LogOddsGrid, empty_grid, to_occupancy_grid
from agent.maps.grid import OccupancyGrid
from agent.maps.planning import PlanningGrid, build_planning_grid
from agent.types import Point, Pose2, RobotId


@dataclass(frozen=True, slots=True)
class MapConfig:
    """How the agent plans on a map being built."""

    rebuild_s: float = 1.0  # the team map is re-planned at most this often (a rebuild is 5-25 ms)
    # edge cost factor through unknown space: known corridors first, unless much longer
    unknown_cost: float = 1.5
    blank_size_m: float = 20.0  # the unknown square around each pursuer's start before any scan


@dataclass(frozen=True, slots=True)
class KnownMap:
    """What the agent plans and searches on.

    ``grid`` is the trinary map (given, or the team map at ``built_s``), ``planner`` its
    traversability graph, ``cells`` the belief cells on it; ``blank`` whether it is rebuilt
    from the team's own maps; ``sources`` what it was built from (this robot's scan count and
    each teammate's map stamp), to tell when something new arrived.
    """

    grid: OccupancyGrid
    planner: PlanningGrid
    cells: BeliefGrid
    built_s: float = -math.inf
    blank: bool = False
    sources: tuple[object, ...] = ()


def given(grid: OccupancyGrid, config: Config, seeds: list[Point]) -> KnownMap:
    """The structure of a map the agent was given (built once, ~0.1 s)."""
    g = config.game
    planner = build_planning_grid(
        grid, config.robot.radius_m, g.clearance_margin_m, g.planning_resolution_m, seeds=seeds
    )
    return KnownMap(grid, planner, bel.build_belief_grid(grid, planner, g.evader_speed_mps))


def aligned(grid: LogOddsGrid, step_m: float) -> LogOddsGrid:
    """``grid`` padded with unknown cells so its origin lies on multiples of ``step_m`` and
    its size is a whole number of steps (the belief cells' lattice)."""
    res = grid.resolution_m
    k = max(1, round(step_m / res))
    step = k * res
    left = round((grid.origin_x_m - math.floor(grid.origin_x_m / step + 1e-9) * step) / res)
    down = round((grid.origin_y_m - math.floor(grid.origin_y_m / step + 1e-9) * step) / res)
    h, w = grid.logodds.shape
    up = -(h + down) % k
    right = -(w + left) % k
    if not (left or down or up or right):
        return grid
    data = np.pad(grid.logodds, ((down, up), (left, right)))
    data.flags.writeable = False
    return LogOddsGrid(data, res, grid.origin_x_m - left * res, grid.origin_y_m - down * res)


def fitted(grid: LogOddsGrid, area_m: tuple[float, float, float, float], step_m: float) -> LogOddsGrid:
    """``grid`` cut or padded (unknown) to the game's area, the area's corners snapped outward to
    multiples of ``step_m`` (the belief cells' lattice)."""
    res = grid.resolution_m
    x0 = math.floor(area_m[0] / step_m + 1e-9) * step_m
    y0 = math.floor(area_m[1] / step_m + 1e-9) * step_m
    w = round((math.ceil(area_m[2] / step_m - 1e-9) * step_m - x0) / res)
    h = round((math.ceil(area_m[3] / step_m - 1e-9) * step_m - y0) / res)
    out = np.zeros((h, w), dtype=np.float32)
    dc = round((grid.origin_x_m - x0) / res)
    dr = round((grid.origin_y_m - y0) / res)
    gh, gw = grid.logodds.shape
    r0, c0 = max(0, dr), max(0, dc)
    r1, c1 = min(h, dr + gh), min(w, dc + gw)
    if r1 > r0 and c1 > c0:
        out[r0:r1, c0:c1] = grid.logodds[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
    out.flags.writeable = False
    return LogOddsGrid(out, res, x0, y0)


def build(team: LogOddsGrid, config: Config, seeds: list[Point], now: float, sources: tuple[object, ...] = (),
          maps: MapConfig | None = None) -> KnownMap:
    """The structure of the team map ``team`` (log-odds), reachable from ``seeds``, inside the
    game's area when one is configured."""
    m = maps or MapConfig()
    g = config.game
    area = g.area_m
    lattice = fitted(team, area, bel.CELL_M) if area is not None else aligned(team, bel.CELL_M)
    occ = to_occupancy_grid(lattice, name="team")
    planner = build_planning_grid(
        occ, config.robot.radius_m, g.clearance_margin_m, g.planning_resolution_m, seeds=seeds,
        unknown_cost=m.unknown_cost,
    )
    cells = bel.build_belief_grid(occ, planner, g.evader_speed_mps, unknown_opaque=True)
    return KnownMap(occ, planner, cells, now, True, sources)


def blank(config: Config, seeds: list[Point], grid: GridConfig | None = None,
          maps: MapConfig | None = None) -> KnownMap:
    """Nothing known yet: the game's area all unknown, or (no area configured) an unknown
    square of ``blank_size_m`` round each start (the team's configured start poses), on the
    team's lattice."""
    m = maps or MapConfig()
    gcfg = grid or GridConfig()
    res = gcfg.resolution_m
    squares = [
        empty_grid(gcfg, Pose2(round(x / res) * res, round(y / res) * res, 0.0), m.blank_size_m)
        for x, y in seeds
    ]
    return build(map_merge.merge(squares, gcfg), config, seeds, -math.inf, maps=m)


def remap_keys(keys: dict[RobotId, int], old: BeliefGrid, new: BeliefGrid) -> dict[RobotId, int]:
    """Belief-cell indices (a search decision's assignment) carried to a rebuilt grid."""
    return {r: new.node_at(*old.xy(k)) for r, k in keys.items()}


def carry_belief(belief: Belief, old: BeliefGrid, new: BeliefGrid) -> Belief:
    """The belief on a rebuilt grid (:func:`agent.estimation.belief.transfer`)."""
    return replace(belief, p=bel.transfer(old, new, belief.p))
