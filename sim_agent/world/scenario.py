"""Who starts where: the team's known start poses and the evader's hiding place.

Pursuers start at the map's ``RobotHome`` cairns labelled ``pursuer<N>`` when present (the
team's known start poses), otherwise in a seeded cluster 1 m apart around one free point.
The evader always starts at a seeded free point far from the pursuers (at least half of the
largest path distance), so the team has to search for it. An exploration-only game
(``game.evader_policy = none``) has no evader.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from agent.config import Config, EvaderPolicy, with_overrides
from agent.maps.grid import OccupancyGrid
from agent.maps.planning import PlanningGrid, build_planning_grid
from agent.types import Odometry, Pose2, RobotId, Role

EVADER_APART_M = 1.0  # several evaders: no two start nearer than this (m)


def team(n_pursuers: int, evader: bool = True, evaders: int = 1) -> list[RobotId]:
    """The default team: pursuers 1..n and evaders 0..evaders-1 (none when ``evader`` is False)."""
    pursuers = [RobotId(Role.PURSUER, i) for i in range(1, n_pursuers + 1)]
    return pursuers + ([RobotId(Role.EVADER, k) for k in range(evaders)] if evader else [])


def exploration_only(config: Config) -> bool:
    """True for a game without an evader (``game.evader_policy = none``), ended by exploration
    or the time limit."""
    return config.game.evader_policy == EvaderPolicy.NONE


def with_game_area(config: Config, grid: OccupancyGrid) -> Config:
    """The game's area (``game.area_m``): the configured one, else the world map's extent (the
    building's outline is what an operator tells the team; what is inside, it maps)."""
    if config.game.area_m is not None:
        return config
    area = (grid.origin_x_m, grid.origin_y_m, grid.origin_x_m + grid.width_m, grid.origin_y_m + grid.height_m)
    return with_overrides(config, "game", area_m=area)


def own_frame(config: Config, rid: RobotId) -> bool:
    """Whether robot ``rid`` plays in its own frame: a pursuer under ``game.unknown_starts``
    (its SLAM frame starts at its start pose, which no teammate knows). The evader knows its
    building and where it is in it (the world frame)."""
    return config.game.unknown_starts and rid.role is Role.PURSUER


def agent_start(config: Config, rid: RobotId, true_start: Pose2) -> Pose2:
    """The start pose an agent is told: its true one in the team frame, or the origin of its
    own frame (``own_frame``)."""
    return Pose2(0.0, 0.0, 0.0) if own_frame(config, rid) else true_start


def agent_config(config: Config, rid: RobotId) -> Config:
    """The config an agent gets: in its own frame, without the game's area (the building's
    outline is in a frame it cannot place)."""
    if not own_frame(config, rid) or config.game.area_m is None:
        return config
    return replace(config, game=replace(config.game, area_m=None))


def agent_odometry(config: Config, rid: RobotId, true_start: Pose2, o: Odometry) -> Odometry:
    """An odometry reading as the agent's driver gives it: the simulator's ground truth
    re-expressed in the agent's own frame when it has one (``own_frame``)."""
    if not own_frame(config, rid) or o.truth is None:
        return o
    return replace(o, truth=true_start.inverse().compose(o.truth))


def game_team(config: Config) -> list[RobotId]:
    """The robots of a configured game: ``sim.pursuers`` pursuers, and the evader unless the
    game is exploration-only."""
    return team(config.sim.pursuers, evader=not exploration_only(config), evaders=config.game.evaders)


def start_poses(
    grid: OccupancyGrid,
    robots: list[RobotId],
    rng: np.random.Generator,
    radius_m: float,
    margin_m: float = 0.12,
) -> dict[RobotId, Pose2]:
    """Start pose of every robot (team frame), deterministic for a given ``rng`` state."""
    homes = [p for p in grid.poses if p.label.startswith("pursuer")]
    seeds = [(p.pose.x_m, p.pose.y_m) for p in homes] or None
    planner = build_planning_grid(grid, radius_m, margin_m, 0.2, seeds=seeds)
    poses: dict[RobotId, Pose2] = {}
    pursuers = [r for r in robots if r.role is Role.PURSUER]
    by_label = {p.label: p.pose for p in homes}
    if all(f"pursuer{r.number}" in by_label for r in pursuers):
        for r in pursuers:
            poses[r] = by_label[f"pursuer{r.number}"]
    else:
        centre = _random_node(planner, rng, min_clear=1.0)
        cands = _nodes_near(planner, centre, len(pursuers))
        for r, (x, y) in zip(pursuers, cands, strict=True):
            poses[r] = Pose2(x, y, float(rng.uniform(-math.pi, math.pi)))
    d = planner.distances_from([(p.x_m, p.y_m) for p in poses.values()])
    far = np.flatnonzero(np.isfinite(d) & (d >= 0.5 * d[np.isfinite(d)].max()))
    far = far[planner.clearance[np.unravel_index(planner.cell_of_node[far], planner.shape)] > 0.5]
    for r in robots:
        if r.role is Role.EVADER:
            node = int(rng.choice(far))
            ex, ey = planner.node_xy(node)
            poses[r] = Pose2(float(ex), float(ey), float(rng.uniform(-math.pi, math.pi)))
            fx, fy = planner.node_xy(far)  # several evaders start apart (not within a metre)
            far = far[(far != node) & (np.hypot(fx - ex, fy - ey) >= EVADER_APART_M)]
    return poses


def _random_node(planner: PlanningGrid, rng: np.random.Generator, min_clear: float) -> tuple[float, float]:
    cells = planner.cell_of_node
    rows, cols = np.unravel_index(cells, planner.shape)
    ok = np.flatnonzero(planner.clearance[rows, cols] >= min_clear)
    node = int(rng.choice(ok if len(ok) else np.arange(len(cells))))
    x, y = planner.node_xy(node)
    return float(x), float(y)


def _nodes_near(planner: PlanningGrid, centre: tuple[float, float], n: int) -> list[tuple[float, float]]:
    """``n`` reachable cell centres near ``centre``, at least 1 m apart, nearest first."""
    d = planner.distances_from([centre])
    order = np.argsort(d, kind="stable")
    picked: list[tuple[float, float]] = []
    for node in order:
        if not np.isfinite(d[node]):
            break
        x, y = planner.node_xy(int(node))
        r, c = np.unravel_index(planner.cell_of_node[int(node)], planner.shape)
        if planner.clearance[r, c] < 0.45:
            continue
        if all(math.dist((float(x), float(y)), p) >= 1.0 for p in picked):
            picked.append((float(x), float(y)))
            if len(picked) == n:
                return picked
    raise ValueError(f"not enough free space near {centre} for {n} pursuers")
