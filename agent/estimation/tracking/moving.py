"""Moving-object measurements from the laser, and the camera's marker as a measurement.

:func:`moving_objects`: the returns of a scan that the static map does not explain (no static
cell within ``explain_radius_m``) and that are not a known teammate (within
``teammate_radius_m`` of a shared position, as :func:`~agent.estimation.localization.mask_robots`
masks them), split into clusters of consecutive beams (a gap of at most ``max_beam_gap``
beams and ``cluster_gap_m`` between neighbouring points), each cluster one measurement at the
body's estimated centre. The arc a laser sees of a round body of radius ρ lies in front of
the centre; ρ is estimated from the arc's width (clipped to the bodies we expect) and the
centre is the mean over the arc's points of each point pushed back along the cluster's
bearing by the circle's depth at its lateral offset, √(ρ² - s²) (a cluster cut by a nearer
return is partly hidden: it takes the typical radius and a larger σ). Clusters wider than
``max_width_m`` (a wall the map does not hold yet) or with fewer than ``min_points`` points are
dropped. All per-beam work is vectorised.

The map is whatever explains static returns: the map being built (a
:class:`~agent.estimation.occupancy.LogOddsGrid`, with a threshold above the trinary one so
that a body standing a scan or two is not "static" yet), a prior
:class:`~agent.maps.grid.OccupancyGrid`, or a boolean array (:class:`StaticMap` and its
adapters). Use the map as it was before this scan was integrated (after, every return
explains itself). A mapper that integrates every return also absorbs a person who stands
still: keep tracked bodies out of the mapper (flag their returns as ``mask_robots`` flags
teammates') to avoid it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.estimation.occupancy import LogOddsGrid
from agent.estimation.perception.detector import detection_to_map
from agent.estimation.tracking.tracks import Measurement, MeasurementKind
from agent.maps.grid import OccupancyGrid
from agent.types import BeamFlag, Detection, LaserScan, Point, Pose2

STATIC_LOGODDS = 1.5  # about two net hits: one scan's hit (0.85) on a body is not yet structure


@dataclass(frozen=True, slots=True)
class StaticMap:
    """Cells that explain laser returns: ``values[row, col] >= occupied_at_least`` (row 0 at
    ``origin_y_m``, as in :mod:`agent.maps.grid`). ``values`` is the caller's array, not
    copied (read-only)."""

    values: NDArray[np.floating[Any]] | NDArray[np.integer[Any]]
    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    occupied_at_least: float


def static_from_occupied(
    occupied: NDArray[np.bool_], origin_x_m: float, origin_y_m: float, resolution_m: float
) -> StaticMap:
    """A boolean occupied array (True: static structure) as a :class:`StaticMap`."""
    cells = np.asarray(occupied, dtype=bool).view(np.uint8)
    return StaticMap(cells, origin_x_m, origin_y_m, resolution_m, 1.0)


def static_from_grid(grid: OccupancyGrid) -> StaticMap:
    """A prior map (occupied: ROS value >= 50, as :meth:`OccupancyGrid.occupied`)."""
    return StaticMap(grid.data, grid.origin_x_m, grid.origin_y_m, grid.resolution_m, 50.0)


def static_from_logodds(grid: LogOddsGrid, occupied_above: float = STATIC_LOGODDS) -> StaticMap:
    """The map being built: cells of log-odds at least ``occupied_above``."""
    return StaticMap(grid.logodds, grid.origin_x_m, grid.origin_y_m, grid.resolution_m, occupied_above)


@dataclass(frozen=True, slots=True)
class MovingConfig:
    """Tuning of the moving-object extraction (m); each constant says why."""

    explain_radius_m: float = 0.12  # a static cell this near explains a return: pose and map error
    teammate_radius_m: float = 0.5  # robot radius 0.25 + the shared poses' error and latency
    cluster_gap_m: float = 0.2  # neighbouring points of one body are nearer than this
    max_beam_gap: int = 2  # beams without a return allowed inside one body's cluster
    min_points: int = 3  # fewer returns do not say where a body is
    max_width_m: float = 0.8  # wider is structure not mapped yet (people are 0.4-0.6 m)
    min_radius_m: float = 0.15  # the bodies we expect: a leg pair or a robot ...
    max_radius_m: float = 0.35  # ... up to a person with a bag
    range_sigma_m: float = 0.02  # the laser's range noise (SICK LMS: ~1 cm; MobileSim-like noise)
    shape_sigma_m: float = 0.06  # bodies are not circles: legs, clothes, partial views
    radius_sigma_m: float = 0.05  # error of the radius estimate, along the beam
    partial_radius_m: float = 0.25  # a partly hidden body's radius: the typical one
    partial_sigma_m: float = 0.12  # a partly hidden body's centre is this uncertain
    join_centres_m: float = 0.3  # two arcs' centres this near are one body (bodies are >= 0.4 m apart)
    min_range_m: float = 0.1  # returns from the robot itself
    max_range_m: float = 10.0  # farther, a body gets too few beams to place it


DEFAULT_MOVING = MovingConfig()


def moving_objects(
    scan: LaserScan,
    pose: Pose2,
    static: StaticMap | None,
    teammates: Sequence[Point] = (),
    cfg: MovingConfig = DEFAULT_MOVING,
) -> list[Measurement]:
    """The moving-object measurements (team frame) of ``scan`` taken at robot pose ``pose``.
    Beams not flagged OK are ignored (pass the scan before teammates' masking, or with it:
    ``teammates`` masks them here too)."""
    sensor = pose.compose(scan.mount)
    r = np.asarray(scan.ranges_m, dtype=np.float64)
    b_local = scan.bearings_rad
    ok = np.isfinite(r) & (r > cfg.min_range_m) & (r < min(cfg.max_range_m, scan.max_range_m))
    if scan.flags is not None:
        ok &= np.asarray(scan.flags) == BeamFlag.OK
    b = b_local + sensor.theta_rad
    x = sensor.x_m + r * np.cos(b)
    y = sensor.y_m + r * np.sin(b)
    if static is not None:
        ok &= ~_explained(static, x, y, ok, cfg.explain_radius_m)
    if len(teammates):
        t = np.asarray(teammates, dtype=np.float64).reshape(-1, 2)
        d2 = (x[:, None] - t[None, :, 0]) ** 2 + (y[:, None] - t[None, :, 1]) ** 2
        ok &= ~(d2 < cfg.teammate_radius_m**2).any(axis=1)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return []
    step = np.hypot(np.diff(x[idx]), np.diff(y[idx]))
    breaks = (np.diff(idx) > cfg.max_beam_gap + 1) | (step > cfg.cluster_gap_m)
    label = np.concatenate(([0], np.cumsum(breaks)))
    count = np.bincount(label)
    first = np.flatnonzero(np.concatenate(([True], breaks)))
    last = np.concatenate((first[1:] - 1, [len(idx) - 1]))
    i0, i1 = idx[first], idx[last]
    rk, bk = r[idx], b_local[idx]
    mean_r = np.bincount(label, rk) / count
    width = np.hypot(x[i1] - x[i0], y[i1] - y[i0]) + mean_r * abs(scan.angle_increment_rad)
    keep = (count >= cfg.min_points) & (width <= cfg.max_width_m)
    if not keep.any():
        return []
    # a cluster whose end beam has a nearer neighbour is partly hidden: its width says only
    # that the body is at least that wide, so it takes the typical radius and a wider σ
    near = mean_r - cfg.cluster_gap_m
    before = np.where(i0 > 0, r[np.maximum(i0 - 1, 0)], np.inf)
    after = np.where(i1 < len(r) - 1, r[np.minimum(i1 + 1, len(r) - 1)], np.inf)
    partial = (before < near) | (after < near)
    rho = np.clip(0.5 * width, cfg.min_radius_m, cfg.max_radius_m)
    rho = np.where(partial, np.maximum(rho, cfg.partial_radius_m), rho)
    mean_b = np.bincount(label, bk) / count
    off = bk - mean_b[label]
    lateral = rk * np.sin(off)
    depth = rk * np.cos(off) + np.sqrt(np.maximum(rho[label] ** 2 - lateral**2, 0.0))
    centre_r = np.bincount(label, depth) / count
    heading = mean_b + sensor.theta_rad
    cx = sensor.x_m + centre_r * np.cos(heading)
    cy = sensor.y_m + centre_r * np.sin(heading)
    shape2 = np.where(partial, cfg.partial_sigma_m, cfg.shape_sigma_m) ** 2
    along = cfg.range_sigma_m**2 / count + shape2 + cfg.radius_sigma_m**2
    across = (0.5 * centre_r * scan.angle_increment_rad) ** 2 + shape2
    c, s = np.cos(heading), np.sin(heading)
    sxx = c * c * along + s * s * across
    syy = s * s * along + c * c * across
    sxy = c * s * (along - across)
    k = np.flatnonzero(keep)
    cx, cy, count = cx[k], cy[k], count[k]
    cov = np.stack((sxx[k], sxy[k], sxy[k], syy[k]), axis=1)
    cx, cy, cov = _join_arcs(cx, cy, count, cov, cfg.join_centres_m)
    stamp = scan.stamp_s
    return [
        Measurement(stamp, (float(x_), float(y_)), (float(c[0]), float(c[1]), float(c[2]), float(c[3])))
        for x_, y_, c in zip(cx, cy, cov, strict=True)
    ]


def _join_arcs(
    cx: NDArray[np.float64], cy: NDArray[np.float64], count: NDArray[np.intp], cov: NDArray[np.float64],
    join_m: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Clusters whose centres are nearer than ``join_m`` as one (a body seen as two arcs round
    a nearer one): their count-weighted mean centre and the larger covariance."""
    n = len(cx)
    if n < 2:
        return cx, cy, cov
    d2 = (cx[:, None] - cx[None, :]) ** 2 + (cy[:, None] - cy[None, :]) ** 2
    near = d2 < join_m**2
    if near.sum() == n:  # only the diagonal
        return cx, cy, cov
    group = np.arange(n)
    for i, j in zip(*np.nonzero(np.triu(near, 1)), strict=True):
        group[group == group[j]] = group[i]
    _, g = np.unique(group, return_inverse=True)
    w = count.astype(np.float64)
    tot = np.bincount(g, w)
    jx, jy = np.bincount(g, w * cx) / tot, np.bincount(g, w * cy) / tot
    jcov = np.zeros((len(tot), 4))
    trace = cov[:, 0] + cov[:, 3]
    for k in np.argsort(trace):  # larger traces written last: each group keeps its largest
        jcov[g[k]] = cov[k]
    return jx, jy, jcov


def _explained(
    static: StaticMap, x: NDArray[np.float64], y: NDArray[np.float64], ok: NDArray[np.bool_], radius_m: float
) -> NDArray[np.bool_]:
    """Which points have a static cell within ``radius_m`` (cells whose centre is that near,
    plus half a cell: a return lies anywhere in its cell)."""
    out = np.zeros(len(x), dtype=bool)
    sel = np.flatnonzero(ok)
    if len(sel) == 0:
        return out
    res = static.resolution_m
    k = math.ceil(radius_m / res)
    dr, dc = np.mgrid[-k:k + 1, -k:k + 1]
    near = np.hypot(dr, dc) * res <= radius_m + 0.5 * res
    dr, dc = dr[near], dc[near]
    col = np.floor((x[sel] - static.origin_x_m) / res).astype(np.intp)[:, None] + dc[None, :]
    row = np.floor((y[sel] - static.origin_y_m) / res).astype(np.intp)[:, None] + dr[None, :]
    h, w = static.values.shape
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    vals = static.values[np.where(inside, row, 0), np.where(inside, col, 0)]
    occ = inside & (vals >= static.occupied_at_least)
    out[sel] = occ.any(axis=1)
    return out


def marker_measurement(detection: Detection, pose: Pose2, stamp_s: float) -> Measurement | None:
    """A camera detection (robot frame, ranged) as a MARKER measurement in the team frame,
    its polar covariance turned Cartesian; None without a range (bearing-only sightings go to
    the belief, not the tracker)."""
    if detection.range_m is None:
        return None
    xy, cov = detection_to_map(pose, detection.bearing_rad, detection.range_m,
                               detection.sigma_bearing_rad, detection.sigma_range_m)
    return Measurement(stamp_s, (float(xy[0]), float(xy[1])),
                       (float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 0]), float(cov[1, 1])),
                       MeasurementKind.MARKER, detection.confidence)
