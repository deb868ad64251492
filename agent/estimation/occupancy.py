"""Log-odds occupancy grid built from laser scans at known (best-particle) poses.

Ray integration is vectorised per scan: the region the beams swept is one polygon (sensor
origin, then every beam end in order, the wedge between two beams cut at the nearer one's
depth), filled by OpenCV in a single call; a scan's visible region is star-shaped from the
sensor, so that is the set of cells the beams crossed without sweeping past a depth jump.
Cells holding a beam end get the "hit" update instead. No-return beams clear free
space up to ``free_range_m`` and mark nothing. The grid grows when a scan reaches past it.
Orientation follows :mod:`agent.maps.grid`: ``logodds[row, col]``, row 0 at ``origin_y_m``.

The agents hold their map as a :class:`TiledGrid`: square tiles on the team lattice (cell
(col, row) has its lower-left corner at (col, row) times the resolution), copy-on-write. A
scan copies only the tiles it changed (not the whole grid), the state stays immutable, and
the changed tiles are the ones whose array is new: what the team shares (issue 13).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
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
    tile_cells: int = 32  # tiles of 1.6 m: a scan changes tens of them, each 1 kB when shared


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


def _footprint(scan: LaserScan, pose: Pose2, config: GridConfig
               ) -> tuple[int, int, NDArray[np.uint8]]:
    """What one scan does to the grid: ``(col0, row0, swept)`` with ``swept`` the window of
    team-lattice cells from (col0, row0) on, 1 where a beam crossed, 2 at a hit, 0 untouched."""
    origin, ends, hit = _beam_ends(scan, pose, config)
    res = config.resolution_m
    # the free polygon stops half a cell short of each hit, so walls are not cleared; between
    # two neighbouring beams it reaches only the nearer one's depth (each beam still clears its
    # own line), so the wedge past a depth jump (a wall's end seen edge-on) never sweeps the
    # wall behind it: vertices in angular order: end_i, then beam i and beam i+1 at that depth
    d = ends - origin
    n = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    reach = np.where(hit, np.maximum(n - 0.5 * res, 0.0), n)
    unit = d / n[:, None]
    depth = np.minimum(reach[:-1], reach[1:])
    wedge = np.stack((unit[:-1] * depth[:, None], unit[1:] * depth[:, None]), axis=1)
    chain = (unit * reach[:, None])[:, None, :]
    body = np.concatenate((chain[:-1], wedge), axis=1).reshape(-1, 2)
    free_poly = origin + np.vstack((body, chain[-1]))
    pts = np.vstack((origin[None, :], free_poly, ends[hit]))
    cells = pts / res  # continuous cell coordinates on the team lattice
    lo = np.floor(cells.min(axis=0)).astype(int)
    hi = np.ceil(cells.max(axis=0)).astype(int) + 1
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
    swept[hc[:, 1], hc[:, 0]] = 2  # hits lie inside the window by construction
    return int(lo[0]), int(lo[1]), swept


def _increments(swept: NDArray[np.uint8], config: GridConfig) -> NDArray[np.float32]:
    lut = np.array([0.0, config.l_free, config.l_hit], dtype=np.float32)
    return lut[swept]


def integrate_scan(grid: LogOddsGrid, scan: LaserScan, pose: Pose2, config: GridConfig
                   ) -> LogOddsGrid:
    """The dense grid after one scan taken at robot pose ``pose`` (world frame); copies the
    grid (offline use: :func:`build_grid`; the agents use :func:`integrate_tiles`)."""
    c0, r0, swept = _footprint(scan, pose, config)
    res = grid.resolution_m
    h, w = swept.shape
    lo = np.array([c0 * res, r0 * res])
    grid = _grow(grid, lo, lo + np.array([w * res, h * res]), config)
    gc, gr = round(grid.origin_x_m / res), round(grid.origin_y_m / res)
    data = grid.logodds.copy()
    win = data[r0 - gr : r0 - gr + h, c0 - gc : c0 - gc + w]
    win += _increments(swept, config)
    np.clip(win, config.l_min, config.l_max, out=win)
    data.flags.writeable = False
    return LogOddsGrid(data, res, grid.origin_x_m, grid.origin_y_m)


TileKey = tuple[int, int]
"""A tile (tx, ty): the cells (col, row) with tx * T <= col < (tx + 1) * T, likewise rows."""

Bounds = tuple[int, int, int, int]
"""An extent in team-lattice cells: (col0, row0, col1, row1), ends excluded."""


@dataclass(frozen=True, slots=True)
class TiledGrid:
    """A log-odds grid held as ``tile_cells``-square float32 tiles on the team lattice.

    Copy-on-write: ``tiles`` (read-only arrays, a dict never mutated once built) shares every
    tile a scan did not change with the grid before it; a missing tile is all unknown (0).
    ``bounds`` is the extent a dense grid of the same scans would have (it grows by
    ``margin_m`` when a scan reaches past it): the dense view's size, not a limit on tiles.
    """

    tiles: Mapping[TileKey, NDArray[np.float32]]
    resolution_m: float
    tile_cells: int
    bounds: Bounds

    def dense(self) -> LogOddsGrid:
        """The grid as one array over ``bounds`` (a copy: for export and tests)."""
        return LogOddsGrid(paint(self.bounds, self.tile_cells, self.tiles), self.resolution_m,
                           self.bounds[0] * self.resolution_m, self.bounds[1] * self.resolution_m)


def paint(bounds: Bounds, tile: int, tiles: Mapping[TileKey, NDArray[np.float32]]) -> NDArray[np.float32]:
    """A read-only float32 array over ``bounds`` holding ``tiles`` (zero elsewhere)."""
    c0, r0, c1, r1 = bounds
    out = np.zeros((r1 - r0, c1 - c0), dtype=np.float32)
    for (tx, ty), a in tiles.items():
        x0, y0 = tx * tile, ty * tile
        a0, b0 = max(x0, c0), max(y0, r0)
        a1, b1 = min(x0 + tile, c1), min(y0 + tile, r1)
        if a1 > a0 and b1 > b0:
            out[b0 - r0 : b1 - r0, a0 - c0 : a1 - c0] = a[b0 - y0 : b1 - y0, a0 - x0 : a1 - x0]
    out.flags.writeable = False
    return out


def empty_tiles(config: GridConfig, center: Pose2, size_m: float = 20.0) -> TiledGrid:
    """An all-unknown tiled grid whose extent is the square of side ``size_m`` round ``center``
    (as :func:`empty_grid`; ``center`` on the lattice)."""
    res = config.resolution_m
    n = max(1, math.ceil(size_m / res))
    c0, r0 = round(center.x_m / res) - n // 2, round(center.y_m / res) - n // 2
    return TiledGrid({}, res, config.tile_cells, (c0, r0, c0 + n, r0 + n))


def _grown(b: Bounds, win: Bounds, pad: int) -> Bounds:
    """``b`` grown to cover ``win``, by ``pad`` more cells on every side that had to grow."""
    c0, r0, c1, r1 = b
    return (
        win[0] - pad if win[0] < c0 else c0,
        win[1] - pad if win[1] < r0 else r0,
        win[2] + pad if win[2] > c1 else c1,
        win[3] + pad if win[3] > r1 else r1,
    )


def integrate_tiles(grid: TiledGrid, scan: LaserScan, pose: Pose2, config: GridConfig) -> TiledGrid:
    """The tiled grid after one scan at robot pose ``pose`` (world frame): only the tiles
    whose cells change are copied (a tile whose touched cells are all at a clamp stays the
    same array, so it is not shared again)."""
    c0, r0, swept = _footprint(scan, pose, config)
    t = grid.tile_cells
    h, w = swept.shape
    tx0, ty0 = c0 // t, r0 // t
    ntx, nty = (c0 + w - 1) // t - tx0 + 1, (r0 + h - 1) // t - ty0 + 1
    dx, dy = c0 - tx0 * t, r0 - ty0 * t
    padded = np.zeros((nty * t, ntx * t), dtype=np.uint8)
    padded[dy : dy + h, dx : dx + w] = swept
    # which tiles the scan touched: the max over each tile's rows, then over its columns
    touched = np.argwhere(padded.reshape(nty, t, ntx * t).max(axis=1).reshape(nty, ntx, t).max(axis=2))
    blocks = padded.reshape(nty, t, ntx, t).swapaxes(1, 2)  # (ty, tx, t, t)
    tiles = dict(grid.tiles)
    if len(touched):
        keys = [(tx0 + i, ty0 + j) for j, i in touched.tolist()]
        zero = np.zeros((t, t), dtype=np.float32)
        old = np.stack([tiles.get(k, zero) for k in keys])
        new = old + _increments(blocks[touched[:, 0], touched[:, 1]], config)
        np.clip(new, config.l_min, config.l_max, out=new)
        for n in np.flatnonzero((new != old).reshape(len(keys), -1).any(axis=1)).tolist():
            tile = new[n].copy()  # its own buffer: a view would keep the whole batch alive
            tile.flags.writeable = False
            tiles[keys[n]] = tile
    pad = int(config.margin_m / grid.resolution_m)
    return TiledGrid(tiles, grid.resolution_m, t, _grown(grid.bounds, (c0, r0, c0 + w, r0 + h), pad))


def build_grid(scans: list[LaserScan], poses: NDArray[np.float64] | list[Pose2],
               config: GridConfig | None = None) -> LogOddsGrid:
    """A grid from scans and the robot poses (N, 3) they were taken at (e.g. the best
    particle's trajectory)."""
    cfg = config or GridConfig()
    plist = [p if isinstance(p, Pose2) else Pose2(float(p[0]), float(p[1]), float(p[2]))
             for p in poses]
    start = plist[0] if plist else Pose2(0.0, 0.0, 0.0)
    res = cfg.resolution_m
    grid = empty_tiles(cfg, Pose2(round(start.x_m / res) * res, round(start.y_m / res) * res, 0.0))
    for scan, pose in zip(scans, plist, strict=True):
        grid = integrate_tiles(grid, scan, pose, cfg)
    return grid.dense()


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
