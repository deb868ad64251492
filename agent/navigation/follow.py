"""The path follower (ours): carrot on the planned path, proportional heading control.

It steers toward a carrot ``lookahead_m`` ahead on the path with a proportional heading
controller, turns in place when the heading error is large, and slows near the goal; the
limit-cycle collision avoidance of the paper sits on top of it (``agent.navigation.move``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agent.types import Point, Pose2, wrap_angle


@dataclass(frozen=True, slots=True)
class FollowerConfig:
    """Gains of the path follower (SI units)."""

    lookahead_m: float = 0.8  # the carrot this far ahead on the path (capped by the wall clearance)
    k_heading: float = 2.0  # turn rate per radian of heading error (1/s)
    turn_in_place_rad: float = math.radians(60.0)  # beyond this heading error the robot turns on the spot


def carrot_index(
    path: tuple[Point, ...], pose: Pose2, lookahead_m: float, window: int = 30
) -> tuple[int, int]:
    """Indices of the path point closest to ``pose`` (among the first ``window``: the follower
    trims what it has passed) and of the carrot ``lookahead_m`` beyond it."""
    best, i = math.inf, 0
    px, py = pose.x_m, pose.y_m
    for k, (x, y) in enumerate(path[:window]):
        d = (x - px) ** 2 + (y - py) ** 2
        if d < best:
            best, i = d, k
    left = lookahead_m
    for k in range(i, len(path) - 1):
        seg = math.dist(path[k], path[k + 1])
        if seg >= left:
            return i, k + 1
        left -= seg
    return i, len(path) - 1


def drive_to(pose: Pose2, target: Point, v_max: float, w_max: float, cfg: FollowerConfig,
             stop_at_m: float = 0.0) -> tuple[float, float]:
    """Unicycle command (v, w) that turns toward ``target`` and drives when roughly facing it:
    turns in place beyond ``cfg.turn_in_place_rad`` of heading error, else v = v_max cos^2(error).
    With ``stop_at_m`` > 0 the speed falls off linearly (1/s) to zero that far short of the
    target.
    """
    dx, dy = target[0] - pose.x_m, target[1] - pose.y_m
    dist = math.hypot(dx, dy)
    err = wrap_angle(math.atan2(dy, dx) - pose.theta_rad)
    w = max(-w_max, min(w_max, cfg.k_heading * err))
    if abs(err) > cfg.turn_in_place_rad:
        return 0.0, w
    v = v_max * math.cos(err) ** 2
    if stop_at_m > 0.0:
        v = min(v, max(0.0, dist - stop_at_m))
    return v, w
