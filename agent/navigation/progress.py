"""No-progress detection and recovery (issue 17; ours).

A robot that wants to move (its goal is not reached) but has not got anywhere for a few
seconds is stuck: a stopped robot or a person stands in a doorway, or (with SLAM drifting
against a prior map) a wall its laser sees but its map does not holds it in front of it while
the follower or a limit cycle keeps pointing it there. The remedy: what blocks it (the laser's
limiting return ahead, taken for a body behind it) becomes a short-lived disc of the planner's
overlay (:meth:`agent.maps.planning.PlanningGrid.plan` goes round it unless there is no other
way), the path is planned again, and a robot pressed against the obstacle first backs off.
Walls the map does not have where the laser sees them (SLAM drifted against a prior map) are
lines, not bodies: the unmapped returns near the robot go into the overlay too.

Progress is displacement: the window restarts whenever the robot gets ``moved_m`` from where it
began, or ``closer_m`` nearer its goal. Pure: :func:`watch` takes the state and returns a new
one; times are the agent's clock (s), positions the team frame (m).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from agent.types import Point, Pose2

Disc = tuple[float, float, float]  # (x, y, radius) in metres


@dataclass(frozen=True, slots=True)
class ProgressConfig:
    """When a robot counts as stuck and how it recovers (SI units)."""

    enabled: bool = True  # off: navigation as before issue 17 (for comparisons)
    evader: bool = False  # the evader re-picks its destination every 1-3 s, which already frees it
    window_s: float = 3.0  # no progress this long = stuck (turning to a new heading takes < 2 s)
    wait_s: float = 10.0  # giving way, for this long (a robot passes a door in a few s): the keeper stopped
    moving_mps: float = 0.2  # a body in the overlay slower than this is planned round, not circled
    moved_m: float = 0.4  # getting this far from where the window began is progress
    closer_m: float = 0.3  # ... and so is getting this much nearer the goal
    goal_jump_m: float = 2.0  # a goal this far from the window's starts a new one (the robot turns round)
    arrived_m: float = 0.6  # nearer its goal than this a robot does not want to move
    reach_m: float = 1.2  # a return nearer than this ahead is what blocks (farther: nothing does)
    body_m: float = 0.26  # what blocks is taken for a body this wide (radius) behind the return: a robot
    margin_m: float = 0.12  # the path keeps the body's centre this far off it (plus both radii)
    unmapped_m: float = 0.12  # returns this far from the map's walls are not on the map (map noise is less)
    spacing_m: float = 0.15  # unmapped returns are thinned to one per cell this wide (a disc each)
    overlay_s: float = 10.0  # the blocker is planned round this long (a person or a robot may move on)
    max_blocks: int = 4  # at most this many at once (the oldest dropped): a few doors, not the map
    backoff_clear_m: float = 0.6  # back off first when the blocking return is this near (centre to return)
    backoff_s: float = 1.0  # ... for this long
    backoff_mps: float = 0.15  # ... this slowly (the laser sees only forward: about 15 cm)
    behind_m: float = 0.35  # backing needs room on the map and no known robot this far behind
    goal_reach_m: float = 1.5  # a goal inside the overlay moves to the nearest free cell this near it


@dataclass(frozen=True, slots=True)
class Block:
    """What one recovery put into the planner's overlay: discs (x, y, radius in m) and the
    time they lapse (s)."""

    discs: tuple[Disc, ...]
    until_s: float


@dataclass(frozen=True, slots=True)
class Progress:
    """The detector between ticks: where and when the current window began, the goal and the
    robot's distance to it then, the overlay and until when it backs off; ``stuck`` counts the
    recoveries (for logs and tests)."""

    anchor: Point | None = None
    anchor_goal: Point | None = None
    anchor_s: float = 0.0
    anchor_goal_m: float = math.inf
    blocks: tuple[Block, ...] = ()
    backoff_until_s: float = -math.inf
    stuck: int = 0


def active(p: Progress, now: float) -> tuple[Block, ...]:
    """The overlay's discs that have not lapsed at ``now``."""
    return tuple(b for b in p.blocks if b.until_s > now)


def inside(point: Point, blocks: Sequence[Block]) -> bool:
    """Whether ``point`` lies in one of the overlay's discs (an obstacle the path goes round)."""
    return any(math.hypot(point[0] - x, point[1] - y) < r for b in blocks for x, y, r in b.discs)


def free_goal(goal: Point, blocks: Sequence[Block], nodes_x_m: NDArray[np.float64],
              nodes_y_m: NDArray[np.float64], reach_m: float, margin_m: float = 0.0) -> Point:
    """``goal``, or when it lies inside the overlay less ``margin_m`` (the evader hides behind
    the body that stopped the robot, the aim point is in it), the nearest planning node within
    ``reach_m`` outside every disc so shrunk: the body cannot be driven through, but it can be
    gone round, and the margin that keeps the path off it need not keep the robot from its
    goal (a capture is within r_s of the evader behind it)."""
    shrunk = [Block(tuple((x, y, r - margin_m) for x, y, r in b.discs), b.until_s) for b in blocks]
    if not inside(goal, shrunk):
        return goal
    blocks = shrunk
    gx, gy = goal
    near = np.flatnonzero((np.abs(nodes_x_m - gx) < reach_m) & (np.abs(nodes_y_m - gy) < reach_m))
    x, y = nodes_x_m[near], nodes_y_m[near]
    free = np.ones(len(near), dtype=bool)
    for b in blocks:
        for cx, cy, r in b.discs:
            free &= (x - cx) ** 2 + (y - cy) ** 2 >= r * r
    if not free.any():
        return goal
    d = (x - gx) ** 2 + (y - gy) ** 2
    k = int(np.argmin(np.where(free, d, np.inf)))
    return float(x[k]), float(y[k])


def blocker(pose: Pose2, front_point: Point | None, front_clearance_m: float, unmapped: Sequence[Point],
            cfg: ProgressConfig, robot_radius_m: float) -> Block | None:
    """The discs to plan round: the limiting return ahead (within ``reach_m``) pushed
    ``body_m`` farther along its bearing (the centre of a body of that radius), radius both
    radii plus the margin; and the ``unmapped`` returns near the robot (a wall the map has
    elsewhere), radius one robot radius plus the margin. None when nothing blocks the way
    ahead (a stall with nothing in front)."""
    if front_point is None or front_clearance_m > cfg.reach_m:
        return None
    dx, dy = front_point[0] - pose.x_m, front_point[1] - pose.y_m
    d = math.hypot(dx, dy)
    if d < 1e-6:
        return None
    k = (d + cfg.body_m) / d
    body = (pose.x_m + k * dx, pose.y_m + k * dy, robot_radius_m + cfg.body_m + cfg.margin_m)
    wall = robot_radius_m + cfg.margin_m
    return Block((body, *((x, y, wall) for x, y in unmapped)), math.inf)


def behind_clear(pose: Pose2, room: bool, others: Sequence[Point], cfg: ProgressConfig,
                 robot_radius_m: float) -> bool:
    """Whether backing ``behind_m`` is safe: the map has room there (``room``, the caller's
    answer from the planner's clearance) and no known robot stands within two radii of it."""
    if not room:
        return False
    c, s = math.cos(pose.theta_rad), math.sin(pose.theta_rad)
    bx, by = pose.x_m - cfg.behind_m * c, pose.y_m - cfg.behind_m * s
    reach = 2.0 * robot_radius_m + 0.05
    return all(
        math.hypot(q[0] - bx, q[1] - by) >= reach or (q[0] - pose.x_m) * c + (q[1] - pose.y_m) * s > 0.0
        for q in others
    )


def behind_point(pose: Pose2, cfg: ProgressConfig) -> Point:
    """Where backing off ends (``behind_m`` straight back)."""
    return (pose.x_m - cfg.behind_m * math.cos(pose.theta_rad),
            pose.y_m - cfg.behind_m * math.sin(pose.theta_rad))


@dataclass(frozen=True, slots=True)
class Verdict:
    """What :func:`watch` found this tick: the new detector state, whether the robot just got
    stuck (re-plan now) and whether it backs off this tick."""

    progress: Progress
    stuck: bool
    backing: bool


def watch(
    p: Progress,
    pose: Pose2,
    goal: Point | None,
    now: float,
    wants_to_move: bool,
    block: Block | None,
    can_back: bool,
    front_return_m: float,
    cfg: ProgressConfig,
    window_s: float | None = None,
) -> Verdict:
    """Advance the detector one tick.

    ``wants_to_move``: the robot has a goal farther than ``arrived_m`` and is not deliberately
    waiting; ``block`` the disc that would be planned round if it is stuck now (from
    :func:`blocker`; None: nothing ahead blocks it, the stall is a wait for the safety gate or
    a turn, and nothing is done); ``can_back`` from :func:`behind_clear`; ``front_return_m``
    the distance from the centre to the blocking return (for the back-off); ``window_s``
    replaces ``cfg.window_s`` (a robot giving way waits ``wait_s``). The window restarts on
    progress, on a new goal, or while the robot does not want to move."""
    here = (pose.x_m, pose.y_m)
    blocks = active(p, now)
    if now < p.backoff_until_s:
        if can_back:
            return Verdict(replace(p, blocks=blocks, anchor=here, anchor_s=now), False, True)
        p = replace(p, backoff_until_s=-math.inf)
    d_goal = math.dist(here, goal) if goal is not None else 0.0
    restart = (
        p.anchor is None
        or not wants_to_move
        or math.dist(here, p.anchor) > cfg.moved_m
        or (goal is not None and (p.anchor_goal is None or math.dist(goal, p.anchor_goal) > cfg.goal_jump_m))
        or d_goal < p.anchor_goal_m - cfg.closer_m
    )
    if restart:
        p = replace(p, anchor=here, anchor_s=now, anchor_goal=goal, anchor_goal_m=d_goal, blocks=blocks)
        return Verdict(p, False, False)
    if now - p.anchor_s < (cfg.window_s if window_s is None else window_s) or block is None:
        return Verdict(replace(p, blocks=blocks), False, False)
    blocks = (*blocks, replace(block, until_s=now + cfg.overlay_s))[-cfg.max_blocks:]
    back = front_return_m < cfg.backoff_clear_m and can_back
    until = now + cfg.backoff_s if back else -math.inf
    p = Progress(anchor=here, anchor_goal=goal, anchor_s=now, anchor_goal_m=d_goal, blocks=blocks,
                 backoff_until_s=until, stuck=p.stuck + 1)
    return Verdict(p, True, back)
