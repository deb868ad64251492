"""Synthetic camera images of the simulated world, for testing the real detection pipeline.

A column raycaster: one ray per image column is marched over the :class:`OccupancyGrid` (all
columns at once with numpy, in chunks so that rays which hit stop costing), refined to the
exact face of the hit cell, and drawn as a wall slice shaded by distance, with floor and
ceiling above and below. Robots (dark Pioneer-sized cylinders), the evader's colour panel and
distractors (coloured boxes or posters, drawn as camera-facing billboards) are projected with
the same pinhole model, hidden behind walls by the per-column depth buffer, and painted far to
near. Units: metres and radians; images are BGR ``uint8``.

The pinhole convention matches :class:`agent.types.CameraModel`: the ray of pixel
column ``c`` leaves at ``atan((W/2 − (c + 0.5)) / f)`` left of the optical axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtri

from agent.maps.grid import OccupancyGrid
from agent.types import BeamFlag, LaserScan, Pose2

_CHUNK_SAMPLES = 48
_PAD = 2


@dataclass(frozen=True, slots=True)
class MarkerPanel:
    """The evader's colour marker: a panel above the robot body (metres, BGR colour).

    Drawn facing the camera at the robot centre, as a marker wrapped around a mast looks from
    any side (a flat panel would vanish edge-on).
    """

    width_m: float = 0.25
    height_m: float = 0.20
    centre_height_m: float = 0.40
    color_bgr: tuple[int, int, int] = (0, 215, 245)


@dataclass(frozen=True, slots=True)
class RenderedRobot:
    """A robot as the camera sees it: a cylinder of this radius and height, maybe a marker."""

    pose: Pose2
    radius_m: float = 0.22
    height_m: float = 0.30
    color_bgr: tuple[int, int, int] = (58, 56, 54)
    marker: MarkerPanel | None = None


@dataclass(frozen=True, slots=True)
class Distractor:
    """A coloured object (box, poster) standing at (x, y), ``bottom_m`` above the floor."""

    x_m: float
    y_m: float
    width_m: float
    height_m: float
    bottom_m: float = 0.0
    color_bgr: tuple[int, int, int] = (0, 150, 255)


@dataclass(frozen=True, slots=True)
class RenderedFrame:
    """An image plus ground truth: per-column wall distance and visible marker pixels."""

    image: NDArray[np.uint8]
    wall_distance_m: NDArray[np.float64]
    marker_pixels: tuple[int, ...] = field(default=())


def cast_rays(
    grid: OccupancyGrid,
    x_m: float,
    y_m: float,
    angles_rad: NDArray[np.float64],
    max_range_m: float,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Distance along each ray to the first occupied cell, and whether it hit an x-facing side.

    Rays are sampled every half cell; the hit is refined by an exact cell traversal between the
    last free sample and the first occupied one. Space outside the grid counts as wall; misses
    return ``max_range_m``.
    """
    res = grid.resolution_m
    n = angles_rad.shape[0]
    dist = np.full(n, max_range_m)
    x_face = np.zeros(n, dtype=bool)
    gx = (x_m - grid.origin_x_m) / res
    gy = (y_m - grid.origin_y_m) / res
    h, w = grid.shape
    if not (0.0 <= gx < w and 0.0 <= gy < h):
        return np.zeros(n), x_face  # outside the map: as if inside a wall
    # Two cells of wall around the map: every ray meets it before any index leaves the
    # padded array, so samples past a ray's first hit may safely read clipped garbage.
    occ = np.pad(grid.occupied(), _PAD, constant_values=True)
    w2 = occ.shape[1]
    flat = occ.ravel()
    dx = np.cos(angles_rad)
    dy = np.sin(angles_rad)
    step = 0.5
    n_samples = int(max_range_m / (step * res)) + 1
    hit_t = np.full(n, -1.0)
    active = np.arange(n)
    start, chunk = 0, _CHUNK_SAMPLES
    gx32, gy32 = np.float32(gx + _PAD), np.float32(gy + _PAD)
    while start < n_samples and active.size:
        t = (np.arange(start, min(start + chunk, n_samples), dtype=np.float32) + 1) * step
        cols = (gx32 + t[:, None] * dx[active].astype(np.float32)).astype(np.int32)
        rows = (gy32 + t[:, None] * dy[active].astype(np.float32)).astype(np.int32)
        idx = rows * w2 + cols
        hit = np.take(flat, idx, mode="clip")
        first = hit.argmax(axis=0)
        got = hit[first, np.arange(active.size)]
        hit_t[active[got]] = t[first[got]]
        active = active[~got]
        start += chunk
        chunk *= 2
    ok = hit_t >= 0.0
    if ok.any():
        # Exact traversal between the last free sample and the hit sample: half a cell apart,
        # so the ray crosses at most one x and one y cell boundary there.
        ddx, ddy = dx[ok], dy[ok]
        t0 = hit_t[ok] - step
        px, py = gx + _PAD + t0 * ddx, gy + _PAD + t0 * ddy
        cx, cy = np.floor(px), np.floor(py)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(ddx > 0, (cx + 1 - px) / ddx, np.where(ddx < 0, (cx - px) / ddx, np.inf))
            ty = np.where(ddy > 0, (cy + 1 - py) / ddy, np.where(ddy < 0, (cy - py) / ddy, np.inf))
        x_first = tx < ty
        c1 = (cx + np.where(x_first, np.sign(ddx), 0)).astype(np.int64)
        r1 = (cy + np.where(x_first, 0, np.sign(ddy))).astype(np.int64)
        first_hit = np.take(flat, r1 * w2 + c1, mode="clip")
        t_cells = t0 + np.where(first_hit, np.minimum(tx, ty), np.maximum(tx, ty))
        face_x = np.where(first_hit, x_first, ~x_first)
        dist[ok] = np.clip(t_cells * res, 0.0, max_range_m)
        x_face[ok] = face_x
    return dist, x_face


def _ray_circle(
    ox: float, oy: float, dx: NDArray[np.float64], dy: NDArray[np.float64],
    cx: float, cy: float, radius: float,
) -> NDArray[np.float64]:
    """Distance along each unit ray to a circle (inf where the ray misses it)."""
    px, py = cx - ox, cy - oy
    b = dx * px + dy * py
    disc = b * b - (px * px + py * py - radius * radius)
    with np.errstate(invalid="ignore"):
        t = b - np.sqrt(disc)
    return np.where((disc > 0.0) & (t > 0.0), t, np.inf)


class _Painter:
    """Projection helpers and the image/label buffers of one render call."""

    def __init__(
        self, camera: Pose2, hfov_rad: float, width: int, height: int,
        camera_height_m: float, tilt_rad: float,
    ) -> None:
        self.cam = camera
        self.w, self.h = width, height
        self.f = (width / 2.0) / math.tan(hfov_rad / 2.0)
        self.hc = camera_height_m
        self.tilt = tilt_rad
        self.offsets = np.arctan((width / 2.0 - (np.arange(width) + 0.5)) / self.f)
        self.cos_off = np.cos(self.offsets)
        self.row_centres = np.arange(height, dtype=np.float64) + 0.5
        self.labels = np.full((height, width), -1, dtype=np.int16)

    def rows(self, height_m: float, depth_m: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """Continuous image row of a point at this height and optical depth."""
        ang = np.arctan2(height_m - self.hc, depth_m) - self.tilt
        return self.h / 2.0 - self.f * np.tan(ang)

    def to_camera(self, x: float, y: float) -> tuple[float, float]:
        """(depth along the optical axis, lateral offset to the left) of a world point."""
        c, s = math.cos(self.cam.theta_rad), math.sin(self.cam.theta_rad)
        dx, dy = x - self.cam.x_m, y - self.cam.y_m
        return c * dx + s * dy, -s * dx + c * dy


def _shade(color: tuple[int, int, int], factor: NDArray[np.float64] | float) -> NDArray[np.float32]:
    """Colour scaled by per-element brightness factors (float32 BGR, shape factor + (3,))."""
    return np.asarray(color, dtype=np.float32) * np.asarray(factor, dtype=np.float32)[..., None]


def _distance_shade(d: NDArray[np.float64] | float) -> NDArray[np.float64]:
    return 1.0 / (1.0 + 0.05 * np.asarray(d, dtype=np.float64))


def render_frame(
    grid: OccupancyGrid,
    camera: Pose2,
    hfov_rad: float,
    width: int,
    height: int,
    robots: Sequence[RenderedRobot] = (),
    distractors: Sequence[Distractor] = (),
    rng: np.random.Generator | None = None,
    *,
    camera_height_m: float = 0.45,
    tilt_rad: float = 0.0,
    max_range_m: float = 30.0,
    wall_height_m: float = 2.0,
    noise_sigma: float = 3.0,
) -> RenderedFrame:
    """Render the view from ``camera`` (world pose of the optical centre, heading = view axis).

    With ``rng`` the image gets a random global gain and Gaussian pixel noise of
    ``noise_sigma`` grey levels. ``marker_pixels[i]`` counts the visible pixels of
    ``robots[i]``'s marker (0 without one), for scoring detectors.
    """
    p = _Painter(camera, hfov_rad, width, height, camera_height_m, tilt_rad)
    angles = camera.theta_rad + p.offsets
    dist, x_face = cast_rays(grid, camera.x_m, camera.y_m, angles, max_range_m)
    depth = dist * p.cos_off

    # Walls, floor, ceiling.
    top = p.rows(wall_height_m, depth)
    bot = p.rows(0.0, depth)
    rc = p.row_centres[:, None]
    below = np.maximum(p.row_centres - height / 2.0, 0.5)
    floor_d = p.f * camera_height_m / below
    ceil_d = p.f * max(wall_height_m - camera_height_m, 0.1) / np.maximum(
        height / 2.0 - p.row_centres, 0.5
    )
    floor_col = _shade((92, 104, 118), 0.55 + 0.45 * _distance_shade(floor_d))
    ceil_col = _shade((205, 205, 200), 0.6 + 0.4 * _distance_shade(ceil_d))
    lower = (p.row_centres >= height / 2.0)[:, None]
    background = _to_u8(np.where(lower, floor_col, ceil_col))[:, None, :]
    hit_x, hit_y = camera.x_m + dist * np.cos(angles), camera.y_m + dist * np.sin(angles)
    along = np.where(x_face, hit_y, hit_x)  # position along the wall: 0.5 m panels
    cell_tone = np.floor(along / 0.5) % 2
    wall_factor = _distance_shade(dist) * np.where(x_face, 1.0, 0.82) * (0.94 + 0.06 * cell_tone)
    wall_col = _to_u8(_shade((168, 170, 176), wall_factor))[None, :, :]
    wall = ((rc >= top[None, :]) & (rc < bot[None, :])).astype(np.uint8)
    img = np.ascontiguousarray(np.broadcast_to(background, (height, width, 3)))
    cv2.copyTo(np.ascontiguousarray(np.broadcast_to(wall_col, img.shape)), wall, img)

    # Objects, far to near.
    dx, dy = np.cos(angles), np.sin(angles)
    items: list[tuple[float, int, object]] = []
    for i, rob in enumerate(robots):
        items.append((camera.distance_to(rob.pose), i, rob))
    for j, dis in enumerate(distractors):
        items.append((math.hypot(dis.x_m - camera.x_m, dis.y_m - camera.y_m), -1 - j, dis))
    items.sort(key=lambda it: -it[0])
    for _, key, obj in items:
        if isinstance(obj, RenderedRobot):
            _paint_robot(p, img, obj, dist, dx, dy)
            if obj.marker is not None:
                m = obj.marker
                bottom = m.centre_height_m - m.height_m / 2.0
                _paint_billboard(
                    p, img, obj.pose.x_m, obj.pose.y_m, m.width_m, bottom,
                    bottom + m.height_m, m.color_bgr, depth, label=key,
                )
        elif isinstance(obj, Distractor):
            _paint_billboard(
                p, img, obj.x_m, obj.y_m, obj.width_m, obj.bottom_m,
                obj.bottom_m + obj.height_m, obj.color_bgr, depth, label=-2,
            )

    img = np.asarray(cv2.GaussianBlur(img, (3, 3), 0.6), dtype=np.uint8)  # optics
    if rng is not None:
        img = _add_noise(img, rng, noise_sigma)
    counts = np.bincount(p.labels[p.labels >= 0].ravel(), minlength=len(robots))
    return RenderedFrame(img, dist, tuple(int(c) for c in counts[: len(robots)]))


def _to_u8(bgr: NDArray[np.float32]) -> NDArray[np.uint8]:
    return np.clip(np.rint(bgr), 0, 255).astype(np.uint8)


def _add_noise(img: NDArray[np.uint8], rng: np.random.Generator, sigma: float) -> NDArray[np.uint8]:
    """Random global gain (0.88–1.08) and Gaussian noise of ``sigma`` levels per channel.

    Noise comes from random bytes mapped through the Gaussian quantile function (a lookup
    table), split into positive and negative parts so that saturating uint8 arithmetic stays
    exact: about ten times faster than drawing normal floats.
    """
    z = ndtri((np.arange(256) + 0.5) / 256.0) * sigma
    pos = np.clip(np.rint(z), 0, 255).astype(np.uint8)
    neg = np.clip(np.rint(-z), 0, 255).astype(np.uint8)
    b = np.frombuffer(rng.bytes(img.size), dtype=np.uint8).reshape(img.shape)
    out = cv2.convertScaleAbs(img, alpha=float(rng.uniform(0.88, 1.08)))
    return np.asarray(cv2.subtract(cv2.add(out, cv2.LUT(b, pos)), cv2.LUT(b, neg)), np.uint8)


def render_view(
    grid: OccupancyGrid,
    camera: Pose2,
    hfov_rad: float,
    width: int,
    height: int,
    robots: Sequence[RenderedRobot] = (),
    distractors: Sequence[Distractor] = (),
    rng: np.random.Generator | None = None,
    **options: float,
) -> NDArray[np.uint8]:
    """The BGR image of :func:`render_frame` (same arguments), without the ground truth."""
    return render_frame(
        grid, camera, hfov_rad, width, height, robots, distractors, rng, **options
    ).image


def _paint_robot(
    p: _Painter,
    img: NDArray[np.uint8],
    rob: RenderedRobot,
    wall_dist: NDArray[np.float64],
    dx: NDArray[np.float64],
    dy: NDArray[np.float64],
) -> None:
    """A shaded cylinder, exact per column (ray-circle distance), behind nearer walls."""
    t = _ray_circle(p.cam.x_m, p.cam.y_m, dx, dy, rob.pose.x_m, rob.pose.y_m, rob.radius_m)
    vis = np.isfinite(t) & (t < wall_dist)
    cols = np.nonzero(vis)[0]
    if cols.size == 0:
        return
    c0, c1 = int(cols[0]), int(cols[-1]) + 1
    tt = np.where(vis[c0:c1], t[c0:c1], 1.0)
    z = np.maximum(tt * p.cos_off[c0:c1], 1e-3)
    top, bot = p.rows(rob.height_m, z), p.rows(0.0, z)
    rc = p.row_centres[:, None]
    mask = (rc >= top[None, :]) & (rc < bot[None, :]) & vis[None, c0:c1]
    nx = (p.cam.x_m + tt * dx[c0:c1] - rob.pose.x_m) / rob.radius_m
    ny = (p.cam.y_m + tt * dy[c0:c1] - rob.pose.y_m) / rob.radius_m
    lambert = np.abs(nx * dx[c0:c1] + ny * dy[c0:c1])
    col = _to_u8(_shade(rob.color_bgr, (0.55 + 0.45 * lambert) * _distance_shade(tt)))
    view = img[:, c0:c1]
    view[mask] = np.broadcast_to(col[None, :, :], view.shape)[mask]
    p.labels[:, c0:c1][mask] = -1


def _paint_billboard(
    p: _Painter,
    img: NDArray[np.uint8],
    x: float,
    y: float,
    width_m: float,
    bottom_m: float,
    top_m: float,
    color: tuple[int, int, int],
    wall_depth: NDArray[np.float64],
    label: int,
) -> None:
    """A camera-facing rectangle centred at (x, y); hidden where a wall is nearer."""
    z, lateral = p.to_camera(x, y)
    if z < 0.05:
        return
    u = p.w / 2.0 - p.f * lateral / z
    half = 0.5 * p.f * width_m / z
    c0 = max(math.ceil(u - half - 0.5), 0)
    c1 = min(math.ceil(u + half - 0.5), p.w)
    r0 = max(math.ceil(float(p.rows(top_m, z)) - 0.5), 0)
    r1 = min(math.ceil(float(p.rows(bottom_m, z)) - 0.5), p.h)
    if c0 >= c1 or r0 >= r1:
        return
    vis = wall_depth[c0:c1] > z
    if not vis.any():
        return
    shade = 0.8 + 0.2 * float(_distance_shade(z))
    img[r0:r1, c0:c1][:, vis] = _to_u8(np.asarray(color, dtype=np.float32) * np.float32(shade))
    p.labels[r0:r1, c0:c1][:, vis] = label


def simulate_scan(
    grid: OccupancyGrid,
    pose: Pose2,
    robots: Sequence[RenderedRobot] = (),
    distractors: Sequence[Distractor] = (),
    *,
    mount: Pose2 | None = None,
    laser_height_m: float = 0.25,
    n_beams: int = 181,
    fov_rad: float = math.pi,
    max_range_m: float = 8.0,
    sigma_m: float = 0.01,
    rng: np.random.Generator | None = None,
    stamp_s: float = 0.0,
) -> LaserScan:
    """A planar laser scan from ``pose`` (robot) seeing walls and robot bodies (for tests/bench).

    Distractors that reach down to the beam plane (``laser_height_m``) block it like a
    cylinder of their width. Beyond ``max_range_m`` a beam reports ``max_range_m`` with flag
    NO_RETURN.
    """
    m = mount or Pose2(0.0, 0.0, 0.0)
    sensor = pose.compose(m)
    inc = fov_rad / (n_beams - 1)
    rel = -fov_rad / 2.0 + inc * np.arange(n_beams)
    angles = sensor.theta_rad + rel
    dist, _ = cast_rays(grid, sensor.x_m, sensor.y_m, angles, max_range_m + 1.0)
    dx, dy = np.cos(angles), np.sin(angles)
    for rob in robots:
        t = _ray_circle(sensor.x_m, sensor.y_m, dx, dy, rob.pose.x_m, rob.pose.y_m, rob.radius_m)
        dist = np.minimum(dist, t)
    for d in distractors:
        if d.bottom_m <= laser_height_m <= d.bottom_m + d.height_m:
            t = _ray_circle(sensor.x_m, sensor.y_m, dx, dy, d.x_m, d.y_m, d.width_m / 2.0)
            dist = np.minimum(dist, t)
    if rng is not None:
        dist = dist + rng.normal(0.0, sigma_m, dist.shape)
    no_return = dist >= max_range_m
    flags = np.where(no_return, BeamFlag.NO_RETURN, BeamFlag.OK).astype(np.uint8)
    ranges = np.where(no_return, max_range_m, np.maximum(dist, 0.0))
    return LaserScan(
        stamp_s=stamp_s,
        angle_min_rad=-fov_rad / 2.0,
        angle_increment_rad=inc,
        ranges_m=ranges,
        max_range_m=max_range_m,
        flags=flags,
        mount=m,
    )
