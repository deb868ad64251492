"""Log-odds occupancy grid built from laser scans at known (best-particle) poses.

Ray integration is vectorised per scan: the region the beams swept is one polygon (sensor
origin, then every beam end in order, the wedge between two beams cut at the nearer one's
depth), filled by OpenCV in a single call; a scan's visible region is star-shaped from the
sensor, so that is the set of cells the beams crossed without sweeping past a depth jump.
Cells holding a beam end get the "hit" update instead. No-return beams clear free
space up to ``free_range_m`` and mark nothing. The grid grows when a scan reaches past it.
Orientation follows :mod:`agent.maps.grid`: ``logodds[row, col]``, row 0 at ``origin_y_m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from agent.types import BeamFlag, LaserScan, Pose2

_SUBPIXEL_BITS = 4  # cv2.fillPoly fixed-point precision: 1/16 cell


@dataclass(frozen=True, slots=True)
class GridConfig:
    """Resolution (m) and log-odds increments of the mapper."""

    resolution_m: float = 0.05
    l_hit: float = 0.85  # log-odds added to a cell holding a beam end (p ≈ 0.7)
    l_free: float = -0.4  # added to a cell a beam crossed (p ≈ 0.4)
    l_min: float = -4.0  # clamps keep the map able to change when the world does
    l_max: float = 4.0
    occupied_above: float = 0.5  # log-odds thresholds for the exported trinary grid:
    free_below: float = -0.3  # one hit, or one pass of a beam, decides a fresh cell
    max_range_m: float = 20.0  # returns beyond are not trusted as hits
    free_range_m: float = 8.0  # free space cleared along no-return beams
    margin_m: float = 5.0  # extra room added when the grid grows


@dataclass(frozen=True, slots=True)
class LogOddsGrid:
    """A log-odds grid (``logodds`` float32, read-only) with its metric placement."""

    logodds: NDArray[np.float32]
    resolution_m: float
    origin_x_m: float
    origin_y_m: float


def empty_grid(config: GridConfig, center: Pose2, size_m: float = 20.0) -> LogOddsGrid:
    """An all-unknown square grid of side ``size_m`` centred on ``center``."""
    n = max(1, math.ceil(size_m / config.resolution_m))
    data = np.zeros((n, n), dtype=np.float32)
    data.flags.writeable = False
    half = n * config.resolution_m / 2.0
    return LogOddsGrid(data, config.resolution_m, center.x_m - half, center.y_m - half)


def _beam_ends(scan: LaserScan, pose: Pose2, config: GridConfig
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Sensor origin (2,), beam end points (N, 2) in the world and which ends are hits."""
    sensor = pose.compose(scan.mount)
    r = np.asarray(scan.ranges_m, dtype=np.float64)
    hit = np.isfinite(r) & (r > 0.0) & (r < min(config.max_range_m, scan.max_range_m))
    if scan.flags is not None:
        hit &= np.asarray(scan.flags) == BeamFlag.OK
    r = np.where(hit, r, np.minimum(np.nan_to_num(r, posinf=config.free_range_m),
                                    config.free_range_m))
    b = scan.bearings_rad + sensor.theta_rad
    ends = np.column_stack((sensor.x_m + r * np.cos(b), sensor.y_m + r * np.sin(b)))
    return np.array([sensor.x_m, sensor.y_m]), ends, hit


def _grow(grid: LogOddsGrid, lo: NDArray[np.float64], hi: NDArray[np.float64],
          config: GridConfig) -> LogOddsGrid:
    """The same grid padded (with unknown cells) to cover the box [lo, hi] plus a margin."""
    res = grid.resolution_m
    h, w = grid.logodds.shape
    left = max(0, math.ceil((grid.origin_x_m - lo[0]) / res))
    down = max(0, math.ceil((grid.origin_y_m - lo[1]) / res))
    right = max(0, math.ceil((hi[0] - (grid.origin_x_m + w * res)) / res))
    up = max(0, math.ceil((hi[1] - (grid.origin_y_m + h * res)) / res))
    if not (left or down or right or up):
        return grid
    pad = int(config.margin_m / res)
    left, down, right, up = (v + pad if v else 0 for v in (left, down, right, up))
    data = np.pad(grid.logodds, ((down, up), (left, right)))
    data.flags.writeable = False
    return LogOddsGrid(data, res, grid.origin_x_m - left * res, grid.origin_y_m - down * res)


def integrate_scan(grid: LogOddsGrid, scan: LaserScan, pose: Pose2, config: GridConfig
                   ) -> LogOddsGrid:
    """The grid after one scan taken at robot pose ``pose`` (world frame)."""
    origin, ends, hit = _beam_ends(scan, pose, config)
    # the free polygon stops half a cell short of each hit, so walls are not cleared; between
    # two neighbouring beams it reaches only the nearer one's depth (each beam still clears its
    # own line), so the wedge past a depth jump (a wall's end seen edge-on) never sweeps the
    # wall behind it: vertices in angular order: end_i, then beam i and beam i+1 at that depth
    d = ends - origin
    n = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    reach = np.where(hit, np.maximum(n - 0.5 * grid.resolution_m, 0.0), n)
    unit = d / n[:, None]
    depth = np.minimum(reach[:-1], reach[1:])
    wedge = np.stack((unit[:-1] * depth[:, None], unit[1:] * depth[:, None]), axis=1)
    chain = (unit * reach[:, None])[:, None, :]
    body = np.concatenate((chain[:-1], wedge), axis=1).reshape(-1, 2)
    free_poly = origin + np.vstack((body, chain[-1]))
    pts = np.vstack((origin[None, :], free_poly, ends[hit]))
    grid = _grow(grid, pts.min(axis=0), pts.max(axis=0), config)
    res = grid.resolution_m
    cells = (pts - [grid.origin_x_m, grid.origin_y_m]) / res  # continuous cell coordinates
    lo = np.maximum(np.floor(cells.min(axis=0)).astype(int), 0)
    hi = np.minimum(np.ceil(cells.max(axis=0)).astype(int) + 1, grid.logodds.shape[::-1])
    # pixel centres sit at integer coordinates in OpenCV, cell centres at +0.5 here
    poly = np.round((cells[: len(free_poly) + 1] - lo - 0.5) * (1 << _SUBPIXEL_BITS)).astype(np.int32)
    swept = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), dtype=np.uint8)
    cv2.fillPoly(swept, [poly.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=_SUBPIXEL_BITS)
    # every beam's own line (a wedge cut short leaves it as a zero-width spike of the polygon)
    tips = poly[1 + 3 * np.arange(len(ends))]
    beams = np.stack((np.broadcast_to(poly[0], tips.shape), tips), axis=1)
    lines = list(beams.reshape(-1, 2, 1, 2))
    cv2.polylines(swept, lines, False, 1, lineType=cv2.LINE_8, shift=_SUBPIXEL_BITS)
    hc = np.floor(cells[len(free_poly) + 1 :]).astype(int) - lo
    ok = (hc[:, 0] >= 0) & (hc[:, 1] >= 0) & (hc[:, 0] < swept.shape[1]) & (hc[:, 1] < swept.shape[0])
    hc = hc[ok]
    swept[hc[:, 1], hc[:, 0]] = 2
    # the whole grid is copied: the agent's step reads the map as it was before this scan
    # (agent.core.step's before_map), so the old value must not change under it
    data = grid.logodds.copy()
    win = data[lo[1]:hi[1], lo[0]:hi[0]]
    step = np.array([0.0, config.l_free, config.l_hit], dtype=np.float32)  # by swept code
    win += step[swept]
    np.clip(win, config.l_min, config.l_max, out=win)
    data.flags.writeable = False
    return LogOddsGrid(data, res, grid.origin_x_m, grid.origin_y_m)


def build_grid(scans: list[LaserScan], poses: NDArray[np.float64] | list[Pose2],
               config: GridConfig | None = None) -> LogOddsGrid:
    """A grid from scans and the robot poses (N, 3) they were taken at (e.g. the best
    particle's trajectory)."""
    cfg = config or GridConfig()
    plist = [p if isinstance(p, Pose2) else Pose2(float(p[0]), float(p[1]), float(p[2]))
             for p in poses]
    grid = empty_grid(cfg, plist[0] if plist else Pose2(0.0, 0.0, 0.0))
    for scan, pose in zip(scans, plist, strict=True):
        grid = integrate_scan(grid, scan, pose, cfg)
    return grid


def to_occupancy_grid(grid: LogOddsGrid, config: GridConfig | None = None,
                      name: str = "slam") -> OccupancyGrid:
    """Trinary :class:`OccupancyGrid` (100 occupied, 0 free, -1 unknown) for planning,
    map merging or :func:`agent.maps.ros.save_ros_map`."""
    cfg = config or GridConfig()
    data = np.full(grid.logodds.shape, UNKNOWN, dtype=np.int8)
    data[grid.logodds < cfg.free_below] = FREE
    data[grid.logodds >= cfg.occupied_above] = OCCUPIED
    return OccupancyGrid(data, grid.resolution_m, grid.origin_x_m, grid.origin_y_m, name=name)


_LUT_STEPS = 16  # log-odds quantised to 1/16 for the image: at most 2 grey levels off


def occupied_255(grid: LogOddsGrid) -> NDArray[np.uint8]:
    """Occupancy probability of every cell scaled to 0..255 (unknown 128), rows as stored.
    Through a lookup table on quantised log-odds: an exp per cell cost ~10 ms on a
    700 x 400 map, and the agent draws its map every 2 s."""
    top = int(np.ceil(float(np.abs(grid.logodds).max(initial=0.0)) * _LUT_STEPS))
    levels = np.arange(-top, top + 1) / _LUT_STEPS
    lut = np.round(255.0 / (1.0 + np.exp(-levels))).astype(np.uint8)
    return lut[np.rint(grid.logodds * _LUT_STEPS).astype(np.int32) + top]


def grid_image(grid: LogOddsGrid) -> NDArray[np.uint8]:
    """Grey image (row 0 at the top, so +y points up): black occupied, white free, grey
    unknown, shaded by occupancy probability."""
    return np.ascontiguousarray((255 - occupied_255(grid))[::-1])
