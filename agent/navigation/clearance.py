"""The way ahead from the latest laser scan: front clearance and unmapped obstacles.

Pure numpy on one scan (a few hundred beams): how far the body can drive straight, on which
side the limiting return lies, and the nearest return ahead that the known map does not
explain (a static obstacle the paper's pursuers go round on a limit cycle).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agent.maps.planning import PlanningGrid
from agent.navigation.move import NavConfig, Surroundings
from agent.types import LaserScan, Pose2


def surroundings(
    scan: LaserScan,
    pose: Pose2 | None,
    planner: PlanningGrid,
    radius_m: float,
    cfg: NavConfig,
    watch_unmapped: bool,
) -> Surroundings:
    """Free distance straight ahead: how far the centre can drive straight before the body
    (radius + ``body_margin_m``) touches a laser return, plus the radius (so a return dead
    ahead reads its own distance, and one beside the body's sweep does not stop the robot in a
    narrow door); and, with ``watch_unmapped``, the nearest return within ``static_range_m``
    ahead that lies farther than ``unmapped_clearance_m`` from the known map's walls (an
    unmapped obstacle, or a robot: :func:`agent.navigation.move.static_obstacle` drops those
    near known robots); with a pose, the limiting return and the unmapped returns within
    ``progress.reach_m`` in the team frame (what a stuck robot plans round,
    :mod:`agent.navigation.progress`)."""
    s = scan
    valid = s.ranges_m > 0.02
    if s.flags is not None:
        valid &= s.flags == 0
    b = s.bearings_rad[valid] + s.mount.theta_rad
    r = s.ranges_m[valid]
    x = s.mount.x_m + r * np.cos(b)
    y = s.mount.y_m + r * np.sin(b)
    body = radius_m + cfg.body_margin_m
    band = (x > 0.0) & (np.abs(y) < body)
    travel = x[band] - np.sqrt(body * body - y[band] ** 2)
    front, side = math.inf, 0.0
    point: tuple[float, float] | None = None
    if len(travel):
        k = int(np.argmin(travel))
        front = float(travel[k]) + radius_m
        fx, fy = float(x[band][k]), float(y[band][k])
        side = 1.0 if fy >= 0.0 else -1.0
        if pose is not None:  # the limiting return in the team frame: what blocks a stuck robot
            c, sn = math.cos(pose.theta_rad), math.sin(pose.theta_rad)
            point = (pose.x_m + c * fx - sn * fy, pose.y_m + sn * fx + c * fy)
    close = _near_unmapped(x, y, r, pose, planner, cfg) if point is not None else ()
    if not watch_unmapped:
        return Surroundings(front, side, None, point, close)
    # only what lies ahead within reach of a limit cycle can obstruct the way
    near = np.flatnonzero((x > 0.0) & (x < cfg.static_range_m) & (np.abs(y) < radius_m + cfg.cycle_margin_m))
    unmapped = None
    if pose is not None and len(near):
        p = pose
        c, sn = math.cos(p.theta_rad), math.sin(p.theta_rad)
        wx = p.x_m + c * x[near] - sn * y[near]
        wy = p.y_m + sn * x[near] + c * y[near]
        h, w = planner.shape
        row = np.clip(((wy - planner.origin_y_m) / planner.resolution_m).astype(np.intp), 0, h - 1)
        col = np.clip(((wx - planner.origin_x_m) / planner.resolution_m).astype(np.intp), 0, w - 1)
        odd = np.flatnonzero(planner.clearance[row, col] > cfg.unmapped_clearance_m)
        if len(odd):
            k = odd[np.argmin(r[near][odd])]
            unmapped = (float(wx[k]), float(wy[k]))
    return Surroundings(front, side, unmapped, point, close)


def _near_unmapped(
    x: NDArray[np.float64], y: NDArray[np.float64], r: NDArray[np.float64], pose: Pose2 | None,
    planner: PlanningGrid, cfg: NavConfig,
) -> tuple[tuple[float, float], ...]:
    """The returns (robot frame ``x``, ``y``, range ``r``) within ``progress.reach_m`` that lie
    ``progress.unmapped_m`` from the map's walls, in the team frame, one per
    ``progress.spacing_m`` cell (what a stuck robot plans round besides the body ahead)."""
    pc = cfg.progress
    k = np.flatnonzero(r < pc.reach_m)
    if pose is None or not len(k):
        return ()
    c, sn = math.cos(pose.theta_rad), math.sin(pose.theta_rad)
    wx = pose.x_m + c * x[k] - sn * y[k]
    wy = pose.y_m + sn * x[k] + c * y[k]
    h, w = planner.shape
    row = np.clip(((wy - planner.origin_y_m) / planner.resolution_m).astype(np.intp), 0, h - 1)
    col = np.clip(((wx - planner.origin_x_m) / planner.resolution_m).astype(np.intp), 0, w - 1)
    odd = planner.clearance[row, col] > pc.unmapped_m
    if not odd.any():
        return ()
    wx, wy = wx[odd], wy[odd]
    cells = np.stack([np.floor(wx / pc.spacing_m), np.floor(wy / pc.spacing_m)], axis=1)
    _, first = np.unique(cells, axis=0, return_index=True)
    first.sort()
    return tuple((float(wx[i]), float(wy[i])) for i in first)
