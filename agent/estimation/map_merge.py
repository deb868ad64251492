"""Team map from the pursuers' SLAM maps, in the team frame of known start poses.

Each robot's SLAM frame starts at its configured start pose in the team frame, so its map is
already in the team frame (DESIGN's known-start-pose mode) and merging is a per-cell sum of
log-odds: the robots' scans are independent evidence about each cell. Every mapper's grid
lies on the same lattice (origins on multiples of the resolution,
:func:`agent.estimation.localization.start_localizer`), so no cell is resampled.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.estimation.occupancy import GridConfig, LogOddsGrid
from agent.protocol.messages import MAP_LOGODDS_SCALE, MapUpdate
from agent.types import Pose2, RobotId


def to_update(grid: LogOddsGrid, sender: RobotId, stamp_s: float) -> MapUpdate:
    """The message carrying ``grid`` (log-odds quantised to 1/16)."""
    q = np.clip(np.round(grid.logodds * MAP_LOGODDS_SCALE), -127, 127).astype(np.int8)
    return MapUpdate(sender, stamp_s, grid.resolution_m, grid.origin_x_m, grid.origin_y_m, q)


def from_update(m: MapUpdate) -> LogOddsGrid:
    """The log-odds grid a map message carries."""
    data = m.logodds.astype(np.float32) / np.float32(MAP_LOGODDS_SCALE)
    data.flags.writeable = False
    return LogOddsGrid(data, m.resolution_m, m.origin_x_m, m.origin_y_m)


class Placed(Protocol):
    """A grid placed in the team frame: a :class:`LogOddsGrid` or a :class:`MapUpdate`."""

    @property
    def logodds(self) -> NDArray[np.generic]: ...
    @property
    def resolution_m(self) -> float: ...
    @property
    def origin_x_m(self) -> float: ...
    @property
    def origin_y_m(self) -> float: ...


def _layout(grids: Sequence[Placed]) -> tuple[list[tuple[int, int]], int, int, int, int]:
    """Each grid's (column, row) offset on the first grid's lattice, and the merged box's
    left, bottom, right and top (cells on that lattice)."""
    res = grids[0].resolution_m
    x0, y0 = grids[0].origin_x_m, grids[0].origin_y_m
    offsets = [(round((g.origin_x_m - x0) / res), round((g.origin_y_m - y0) / res)) for g in grids]
    left = min(c for c, _ in offsets)
    down = min(r for _, r in offsets)
    right = max(c + g.logodds.shape[1] for (c, _), g in zip(offsets, grids, strict=True))
    up = max(r + g.logodds.shape[0] for (_, r), g in zip(offsets, grids, strict=True))
    return offsets, left, down, right, up


def merged_shape(grids: Sequence[Placed]) -> tuple[int, int]:
    """(rows, columns) of the grid :func:`merge` would make of ``grids`` (same resolution),
    without making it: so a receiver can refuse a map that would grow the team map too far."""
    _, left, down, right, up = _layout(grids)
    return up - down, right - left


def merge(grids: Sequence[LogOddsGrid], config: GridConfig | None = None) -> LogOddsGrid:
    """One grid covering all of ``grids``: log-odds summed per cell and clamped to the
    mapper's limits. All grids must share the resolution; origins are snapped to the first
    grid's lattice (exact when the mappers align their grids, as ours do)."""
    if not grids:
        raise ValueError("merge needs at least one grid")
    cfg = config or GridConfig()
    res = grids[0].resolution_m
    if any(not math.isclose(g.resolution_m, res, rel_tol=1e-9) for g in grids):
        raise ValueError("maps to merge must share one resolution")
    x0, y0 = grids[0].origin_x_m, grids[0].origin_y_m
    offsets, left, down, right, up = _layout(grids)
    out = np.zeros((up - down, right - left), dtype=np.float32)
    for (c, r), g in zip(offsets, grids, strict=True):
        h, w = g.logodds.shape
        out[r - down : r - down + h, c - left : c - left + w] += g.logodds
    np.clip(out, cfg.l_min, cfg.l_max, out=out)
    out.flags.writeable = False
    return LogOddsGrid(out, res, x0 + left * res, y0 + down * res)


def transformed(m: MapUpdate, t: Pose2, frame: RobotId | None) -> MapUpdate:
    """A teammate's map in this robot's frame: its cells moved by ``t`` (the teammate's frame
    into this one, p_me = R p_peer + (x, y)) onto this robot's lattice (origin on multiples of
    the resolution, so it merges cell for cell), bilinear in log-odds; cells it does not
    cover are unknown (0)."""
    r = m.resolution_m
    h, w = m.logodds.shape
    c, s = math.cos(t.theta_rad), math.sin(t.theta_rad)
    xs = m.origin_x_m + np.array([0.0, w * r, 0.0, w * r])
    ys = m.origin_y_m + np.array([0.0, 0.0, h * r, h * r])
    tx, ty = c * xs - s * ys + t.x_m, s * xs + c * ys + t.y_m
    x0, y0 = math.floor(tx.min() / r) * r, math.floor(ty.min() / r) * r
    cols = max(1, math.ceil((tx.max() - x0) / r))
    rows = max(1, math.ceil((ty.max() - y0) / r))
    # source cell (col, row) centre -> destination cell (col, row), both in cell units
    bx = (c * (m.origin_x_m + r / 2) - s * (m.origin_y_m + r / 2) + t.x_m - x0) / r - 0.5
    by = (s * (m.origin_x_m + r / 2) + c * (m.origin_y_m + r / 2) + t.y_m - y0) / r - 0.5
    affine = np.array([[c, -s, bx], [s, c, by]], dtype=np.float64)
    src = m.logodds.astype(np.float32)
    out = cv2.warpAffine(src, affine, (cols, rows), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0.0)
    q = np.clip(np.round(out), -127, 127).astype(np.int8)
    return MapUpdate(m.sender, m.stamp_s, r, x0, y0, q, frame)
