"""Evader detection: a salient colour marker found in camera frames, ranged by the laser.

Pipeline per frame (≈1 ms at 320×240): HSV threshold → opening/closing → external contours →
shape filters (area, aspect, fill ratio, solidity) → geometric plausibility (apparent size
and image row against the marker's known size and height, at the laser range when there is
one) → laser support → several candidates, each with a confidence in [0, 1].

Laser support is the physical check that tells the marker from things of its colour: the
marker is carried by a robot, so the laser plane must cut a free-standing, robot-sized body at
the marker's bearing (a short cluster of returns about the robot's diameter wide, standing in
front of what lies behind it), where a poster of the same colour hangs on a wall, whose returns
run on continuously (:func:`laser_support`). A laser return much nearer than the marker's
apparent size implies is an occluder (a teammate in front, the marker showing above its body):
the robot is looked for past the occluder, else the size-implied range is reported with a
larger σ (:func:`range_evidence`). Only the image and the robot's own scan are used.

Geometry is the pinhole model: a pixel column ``u`` (pixel centres at integer ``u``) looks
along ``bearing = pan − atan((u − cx)/f)`` with ``cx = (width − 1)/2`` and ``f`` the focal
length in pixels, from the horizontal field of view at zoom 0 and the optical zoom ratio.
Bearings are CCW-positive in the robot frame; :class:`~agent.types.Detection` values are
expressed from the robot origin (the camera mount offset is removed once the range is known).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.types import BeamFlag, Detection, DetectionSet, LaserScan, Pose2, wrap_angle


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Intrinsics and mounting of a pan-tilt-zoom camera.

    ``hfov_wide_rad`` is the horizontal field of view at zoom 0; the focal length grows
    linearly with zoom up to ``zoom_ratio`` times at zoom 1. ``mount`` is the pan axis on the
    robot (``theta_rad``: where pan 0 looks); ``height_m`` the optical centre above the floor.
    """

    width_px: int = 320
    height_px: int = 240
    hfov_wide_rad: float = math.radians(48.8)
    zoom_ratio: float = 12.0
    mount: Pose2 = field(default_factory=lambda: Pose2(0.0, 0.0, 0.0))
    height_m: float = 0.45

    @property
    def cx_px(self) -> float:
        return (self.width_px - 1) / 2.0

    @property
    def cy_px(self) -> float:
        return (self.height_px - 1) / 2.0

    def focal_px(self, zoom: float = 0.0) -> float:
        """Focal length in pixels at ``zoom`` in [0, 1]."""
        z = min(max(zoom, 0.0), 1.0)
        wide = (self.width_px / 2.0) / math.tan(self.hfov_wide_rad / 2.0)
        return wide * (1.0 + (self.zoom_ratio - 1.0) * z)

    def hfov_rad(self, zoom: float = 0.0) -> float:
        """Horizontal field of view at ``zoom``."""
        return 2.0 * math.atan((self.width_px / 2.0) / self.focal_px(zoom))

    def column_bearing(self, u_px: float, pan_rad: float, zoom: float = 0.0) -> float:
        """Bearing (rad, robot frame, from the camera) of image column ``u_px``."""
        return wrap_angle(
            self.mount.theta_rad + pan_rad - math.atan((u_px - self.cx_px) / self.focal_px(zoom))
        )


@dataclass(frozen=True, slots=True)
class MarkerConfig:
    """What the marker looks like and how strictly candidates are filtered.

    HSV bounds use OpenCV's scale (H 0–179, S and V 0–255); the default accepts saturated
    yellow (about 40°–68° hue) and rejects orange. Sizes are metres, pixel sizes at 320 px.
    ``size_tolerance`` is the σ of log(apparent/expected height), ``aspect_tolerance`` that of
    log(apparent/true width-to-height ratio), ``row_tolerance`` the σ of the image-row error in
    marker heights. The laser hits the evader's body, whose centre (where
    the marker is) lies ``body_radius_m`` farther.

    Laser support (:func:`laser_support`): neighbouring returns more than ``jump_min_m`` or
    ``jump_beams`` beam spacings apart in range belong to different objects, unless the step
    continues a straight line (within ``line_tolerance`` × that jump); a robot's cluster is
    ``robot_width_min_m``–``robot_width_max_m`` wide; the confidence factors for a return on a
    long surface, a narrow free-standing one and one wedged between nearer returns are
    ``wall_support``, ``narrow_support`` and ``wedged_support``; a long cluster still counts as
    a robot when it bulges like one (circle fit within ``bulge_tolerance_m`` RMS). Apparent
    size: height and width agree within ``size_agreement`` (log) or the larger-looking one
    counts; the range it implies has the relative σ ``size_range_sigma`` (≈0.03 measured on the
    simulator's renders; a real camera may need more). A laser return nearer than that range by
    more than ``occluder_margin`` (log) is an occluder (:func:`range_evidence`): a robot hidden
    behind it gets ``hidden_support``, one that the beams past it should see but do not
    ``absent_support``; ``body_core`` is the part of the body's angular width searched.
    """

    hsv_low: tuple[int, int, int] = (20, 110, 80)
    hsv_high: tuple[int, int, int] = (34, 255, 255)
    width_m: float = 0.25
    height_m: float = 0.20
    centre_height_m: float = 0.40
    body_radius_m: float = 0.22
    open_px: int = 3
    close_px: int = 3
    min_area_px: int = 12
    max_area_frac: float = 0.5
    aspect_range: tuple[float, float] = (0.3, 4.0)
    min_fill: float = 0.5
    min_solidity: float = 0.7
    size_tolerance: float = 0.3
    row_tolerance: float = 0.6
    aspect_tolerance: float = 0.5
    min_confidence: float = 0.05
    max_candidates: int = 8
    sigma_pixel: float = 1.0
    sigma_pan_rad: float = math.radians(0.5)
    sigma_range_m: float = 0.05
    max_beam_window_rad: float = math.radians(3.0)
    jump_min_m: float = 0.15
    jump_beams: float = 1.5
    robot_width_min_m: float = 0.2
    robot_width_max_m: float = 0.6
    wall_support: float = 0.3
    narrow_support: float = 0.5
    wedged_support: float = 0.5
    line_tolerance: float = 0.4
    bulge_tolerance_m: float = 0.02
    size_agreement: float = 0.15
    occluder_margin: float = 0.1
    size_range_sigma: float = 0.05
    body_core: float = 0.8
    hidden_support: float = 0.8
    absent_support: float = 0.2


@dataclass(frozen=True, slots=True)
class Blob:
    """A colour region that passed the shape filters (pixel units, image coordinates)."""

    u_px: float
    v_px: float
    x_px: int
    y_px: int
    width_px: int
    height_px: int
    area_px: int
    fill: float
    solidity: float

    @property
    def shape_score(self) -> float:
        """1 for a solid rectangle, lower for ragged or hollow shapes."""
        return min(1.0, self.fill * self.solidity / 0.9)


def threshold_marker(bgr: NDArray[np.uint8], cfg: MarkerConfig) -> NDArray[np.uint8]:
    """Binary mask (0/255) of marker-coloured pixels after opening and closing."""
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, np.array(cfg.hsv_low, np.uint8), np.array(cfg.hsv_high, np.uint8))
    if cfg.open_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (cfg.open_px, cfg.open_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    if cfg.close_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (cfg.close_px, cfg.close_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    return np.asarray(mask, dtype=np.uint8)


def find_blobs(mask: NDArray[np.uint8], cfg: MarkerConfig) -> list[Blob]:
    """Contours of the mask that pass the area, aspect, fill and solidity filters."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    max_area = cfg.max_area_frac * mask.shape[0] * mask.shape[1]
    lo_aspect, hi_aspect = cfg.aspect_range
    blobs: list[Blob] = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if w * h < cfg.min_area_px or not lo_aspect <= w / h <= hi_aspect:
            continue
        roi = mask[y : y + h, x : x + w]
        m = cv2.moments(roi, binaryImage=True)
        area = m["m00"]
        if not cfg.min_area_px <= area <= max_area:
            continue
        fill = area / (w * h)
        hull_area = cv2.contourArea(cv2.convexHull(c))
        solidity = cv2.contourArea(c) / hull_area if hull_area > 0 else 1.0
        if fill < cfg.min_fill or solidity < cfg.min_solidity:
            continue
        blobs.append(
            Blob(
                u_px=x + m["m10"] / area,
                v_px=y + m["m01"] / area,
                x_px=x,
                y_px=y,
                width_px=w,
                height_px=h,
                area_px=int(area),
                fill=fill,
                solidity=solidity,
            )
        )
    return blobs


@dataclass(frozen=True, slots=True)
class ScanPoints:
    """A laser scan's beams seen from the camera, in scan order.

    ``x_m``, ``y_m``, ``dist_m`` and ``angle_rad``: beam endpoints relative to the camera (robot
    axes); ``origin`` the laser's position and ``ranges_m``/``beam_rad`` the raw ranges and beam
    directions from there. ``hit`` marks beams with a return (flag OK or ROBOT, finite, inside
    the range), ``empty`` those that saw nothing within the range (NO_RETURN or at the maximum).
    """

    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    dist_m: NDArray[np.float64]
    angle_rad: NDArray[np.float64]
    ranges_m: NDArray[np.float64]
    beam_rad: NDArray[np.float64]
    origin: tuple[float, float]
    hit: NDArray[np.bool_]
    empty: NDArray[np.bool_]
    increment_rad: float

    @classmethod
    def from_scan(cls, scan: LaserScan, camera_mount: Pose2 | None = None) -> ScanPoints:
        cam = camera_mount or Pose2(0.0, 0.0, 0.0)
        r = np.asarray(scan.ranges_m, dtype=np.float64)
        finite = np.isfinite(r)
        hit = finite & (r > 0.0) & (r < scan.max_range_m)
        empty = ~finite | (r >= scan.max_range_m)
        if scan.flags is not None:
            flags = np.asarray(scan.flags)
            hit &= (flags == BeamFlag.OK) | (flags == BeamFlag.ROBOT)
            empty = (empty | (flags == BeamFlag.NO_RETURN)) & ~hit
        m = scan.mount
        a = m.theta_rad + scan.bearings_rad
        rr = np.where(finite, r, 0.0)
        ox, oy = m.x_m - cam.x_m, m.y_m - cam.y_m
        x = ox + rr * np.cos(a)
        y = oy + rr * np.sin(a)
        return cls(x, y, np.hypot(x, y), np.arctan2(y, x), rr, a, (ox, oy), hit, empty,
                   abs(scan.angle_increment_rad))

    def angle_offsets(self, bearing_rad: float) -> NDArray[np.float64]:
        """|angle − bearing| (rad) of every beam endpoint seen from the camera; inf without a hit."""
        d = np.abs((self.angle_rad - bearing_rad + math.pi) % (2.0 * math.pi) - math.pi)
        return np.where(self.hit, d, np.inf)


def median_range(
    points: ScanPoints, bearing_rad: float, half_width_rad: float, max_beams: int = 5
) -> float | None:
    """Median camera distance of the (at most ``max_beams``) returns closest in angle to
    ``bearing_rad`` within ``half_width_rad`` (the nearest one if none is that close but one lies
    within twice the window); None when no return looks that way."""
    d_ang = points.angle_offsets(bearing_rad)
    order = np.argsort(d_ang)
    if not np.isfinite(d_ang[order[0]]):
        return None
    inside = order[d_ang[order] <= half_width_rad][:max_beams]
    if inside.size == 0:
        if d_ang[order[0]] > 2.0 * half_width_rad:
            return None
        inside = order[:1]
    return float(np.median(points.dist_m[inside]))


def range_from_scan(
    scan: LaserScan,
    bearing_rad: float,
    camera_mount: Pose2 | None = None,
    half_width_rad: float = math.radians(1.0),
    max_beams: int = 5,
) -> float | None:
    """Range (m) from the camera along ``bearing_rad`` (robot frame), measured by the laser.

    Beam endpoints are moved into the robot frame (laser mount), then seen from the camera
    position, so the parallax between the two sensors is handled. Returns the median distance
    of the (at most ``max_beams``) valid beams (flag OK or ROBOT: the evader is a robot) closest
    in angle within ``half_width_rad`` (the nearest beam if none is that close but one lies
    within twice the window); None when no valid beam looks that way.
    """
    return median_range(ScanPoints.from_scan(scan, camera_mount), bearing_rad, half_width_rad,
                        max_beams)


def _covers(scan: LaserScan, bearing_rad: float) -> bool:
    """Whether the scan has a beam pointing at ``bearing_rad`` (robot frame) from its mount."""
    rel = wrap_angle(bearing_rad - scan.mount.theta_rad - scan.angle_min_rad)
    span = scan.angle_increment_rad * (len(scan.ranges_m) - 1)
    return 0.0 <= rel % (2.0 * math.pi) <= span


SIDE_BEHIND = "behind"  # the next return is farther, or there is none: free space behind
SIDE_NEARER = "nearer"  # the next return is nearer: something in front hides the rest
SIDE_EDGE = "edge"  # the scan ends (or only unusable beams follow)
SIDE_LONG = "long"  # the surface goes on farther than a robot is wide


@dataclass(frozen=True, slots=True)
class LaserSupport:
    """What the laser sees at a bearing: a free-standing, robot-sized object or a long surface.

    ``surface_m`` is the camera's distance to the return nearest that bearing, ``width_m`` the
    extent of the continuous surface it belongs to (beams ``first`` … ``last``), ``sides`` how
    that surface ends on either side (``SIDE_*``, in scan order); ``score`` in [0, 1] is how
    well it fits the body of a robot (see :func:`laser_support`).
    """

    surface_m: float
    width_m: float
    sides: tuple[str, str]
    score: float
    first: int
    last: int


def _jump(cfg: MarkerConfig, dist_m: float, increment_rad: float) -> float:
    """Range step (m) between neighbouring beams that separates two objects at this distance."""
    return max(cfg.jump_min_m, cfg.jump_beams * dist_m * increment_rad)


def _on_line(points: ScanPoints, p: int, j: int, k: int, tol_m: float) -> bool:
    """Whether beam ``k``'s return lies on the straight line through returns ``p`` and ``j``
    (within ``tol_m`` along the beam) at a spacing like theirs: a wall seen at a grazing angle,
    whose returns spread out gradually, not a range jump past the steep edge of a robot."""
    ox, oy = points.origin
    vx, vy = points.x_m[j] - points.x_m[p], points.y_m[j] - points.y_m[p]
    gap = math.hypot(points.x_m[k] - points.x_m[j], points.y_m[k] - points.y_m[j])
    if gap > _SPREAD * math.hypot(vx, vy):
        return False
    ux, uy = math.cos(points.beam_rad[k]), math.sin(points.beam_rad[k])
    den = ux * vy - uy * vx
    if abs(den) < 1e-9:
        return False
    s = ((points.x_m[j] - ox) * vy - (points.y_m[j] - oy) * vx) / den
    return s > 0.0 and abs(points.ranges_m[k] - s) <= tol_m


_SPREAD = 2.5  # neighbouring returns on one straight wall are at most this much farther apart


def robot_bulge(points: ScanPoints, bearing_rad: float, cfg: MarkerConfig) -> bool:
    """Whether the returns around ``bearing_rad`` (from the camera) bulge towards the camera like
    the front of a robot's round body centred on that bearing, rather than lying on a line.

    Returns within 0.9 body radii of the bearing's line and at most a radius behind the
    nearest (at least four, on both sides of the centre) are fitted with the body's circle (its
    distance the only unknown) and with a straight line; the circle must fit within
    ``bulge_tolerance_m`` RMS, at least twice as well as the line and better by four times that
    tolerance squared (so that a few noisy returns on a wall do not pass). This finds a robot
    that touches something of its depth (a wall beside it, another robot), which makes one long
    cluster; with 1° beams it needs the robot within ~5 m.
    """
    R = cfg.body_radius_m
    c, s = math.cos(bearing_rad), math.sin(bearing_rad)
    depth = points.x_m * c + points.y_m * s
    lateral = -points.x_m * s + points.y_m * c
    near = points.hit & (depth > 0.0) & (np.abs(lateral) <= 0.9 * R)
    if not near.any():
        return False
    front = float(depth[near].min())
    sel = near & (depth <= front + R)
    lat, dep = lateral[sel], depth[sel]
    n = lat.size
    if n < 4 or lat.min() > -0.4 * R or lat.max() < 0.4 * R:
        return False
    circle = dep + np.sqrt(R * R - lat * lat)
    sse_circle = float(np.sum((circle - circle.mean()) ** 2))
    a = np.vstack([lat, np.ones_like(lat)]).T
    _, res, *_ = np.linalg.lstsq(a, dep, rcond=None)
    sse_line = float(res[0]) if res.size else 0.0
    tol2 = cfg.bulge_tolerance_m**2
    return (sse_circle <= 0.5 * sse_line and sse_circle <= n * tol2
            and sse_line - sse_circle >= 4.0 * tol2)


def _smooth(points: ScanPoints, j: int, k: int, step: int, tol_m: float) -> bool:
    """Whether the step from return ``j`` to its neighbour ``k`` continues a straight surface:
    the two returns before ``j`` and ``j`` itself on one line that ``k`` continues, or the same
    backwards from the two returns after ``k``. Four returns in a row: the steep edge of a
    robot's round front, which the line of its last three returns may happen to continue into
    the wall behind, is curved."""
    n = len(points.dist_m)

    def line(a: int, b: int, c: int, d: int) -> bool:
        ok = all(0 <= i < n and bool(points.hit[i]) for i in (a, b))
        return ok and _on_line(points, a, b, c, tol_m) and _on_line(points, b, c, d, tol_m)

    return line(j - 2 * step, j - step, j, k) or line(k + 2 * step, k + step, k, j)


def laser_support(
    points: ScanPoints, bearing_rad: float, cfg: MarkerConfig, window_rad: float = 0.0
) -> LaserSupport | None:
    """How robot-like the laser return at ``bearing_rad`` (from the camera) is; None: no return.

    The marker rides on a robot, so the laser plane cuts a free-standing body there: a short
    cluster of returns about the robot's diameter wide, with a range jump to farther returns (or
    none) on at least one side. A poster hangs on a wall, whose returns go on smoothly well
    beyond a robot's width. Starting at the return nearest the bearing (within ``window_rad``,
    at least half a beam spacing), the cluster grows beam by beam while neighbouring ranges
    differ by less than ``jump_min_m`` or ``jump_beams`` beam spacings (1° beams are 0.14 m apart
    at 8 m; a robot close to a wall still stands ~0.2 m or more in front of it), or the step
    continues a straight line (within ``line_tolerance`` of that jump: a wall seen at a grazing
    angle, whose neighbouring ranges differ a lot). Score: ``wall_support`` when the surface
    runs on longer than ``robot_width_max_m`` (plus a beam spacing), unless the returns bulge
    like a robot's front there (:func:`robot_bulge`: a robot touching a wall or another robot
    beside it); ``wedged_support`` when nearer returns close it on both sides (seen through a
    gap); ``narrow_support`` for a free-standing cluster narrower than ``robot_width_min_m``
    (a pole, a table leg); otherwise 1.
    """
    d_ang = points.angle_offsets(bearing_rad)
    c = int(np.argmin(d_ang))
    if d_ang[c] > max(window_rad, 0.5 * points.increment_rad + 1e-9):
        return None
    x, y, dist = points.x_m, points.y_m, points.dist_m
    r0 = float(dist[c])
    spacing = r0 * points.increment_rad
    jump = _jump(cfg, r0, points.increment_rad)
    longest = cfg.robot_width_max_m + spacing
    n = len(dist)

    def walk(step: int) -> tuple[str, int]:
        j = k = c
        while True:
            k += step
            if k < 0 or k >= n or abs(k - j) > 3:  # the end, or too many dazzled beams
                return SIDE_EDGE, j
            if points.empty[k]:
                return SIDE_BEHIND, j
            if not points.hit[k]:  # a dazzled beam: look past it
                continue
            d = dist[k] - dist[j]
            if abs(d) > jump and not _smooth(points, j, k, step, cfg.line_tolerance * jump):
                return (SIDE_BEHIND if d > 0 else SIDE_NEARER), j
            j = k
            if math.hypot(x[j] - x[c], y[j] - y[c]) > longest:
                return SIDE_LONG, j

    left, i0 = walk(-1)
    right, i1 = walk(1)
    width = math.hypot(x[i1] - x[i0], y[i1] - y[i0])
    sides = (left, right)
    if SIDE_LONG in sides or width > longest:
        score = 1.0 if robot_bulge(points, bearing_rad, cfg) else cfg.wall_support
    elif SIDE_BEHIND not in sides:
        score = cfg.wedged_support
    elif sides == (SIDE_BEHIND, SIDE_BEHIND) and width + spacing < cfg.robot_width_min_m:
        score = cfg.narrow_support
    else:
        score = 1.0
    return LaserSupport(r0, width, sides, score, min(i0, i1), max(i0, i1))


BODY_SEEN = "seen"
BODY_ABSENT = "absent"
BODY_HIDDEN = "hidden"


def body_behind_occluder(
    points: ScanPoints,
    bearing_rad: float,
    centre_m: float,
    occluder: LaserSupport,
    cfg: MarkerConfig,
    max_range_m: float,
) -> tuple[str, float | None]:
    """Look for the marker's robot, ``centre_m`` away (its size-implied range), behind the
    nearer return ``occluder`` (distances from the camera).

    Beams inside the body's angular half-width (``body_core`` × asin(R/centre)) that pass the
    occluder's cluster show what lies there. A robot-like return (:func:`laser_support`) at the
    body's surface (within 2 ``size_range_sigma`` of the size-implied range) gives
    ``(BODY_SEEN, centre distance)`` from the nearest such return and its angle off the
    bearing (circle geometry); returns only beyond the body, part of a wall, or no return where
    the laser would reach the body mean nothing robot-sized stands there: ``(BODY_ABSENT,
    None)``; otherwise (every such beam on the occluder, or something in between, or a return
    seen through a gap only) ``(BODY_HIDDEN, None)``.
    """
    R = cfg.body_radius_m
    half = cfg.body_core * math.asin(min(1.0, R / max(centre_m, R)))
    d_ang = np.abs((points.angle_rad - bearing_rad + math.pi) % (2.0 * math.pi) - math.pi)
    idx = np.nonzero(d_ang <= max(half, 0.5 * points.increment_rad))[0]
    jump = _jump(cfg, occluder.surface_m, points.increment_rad)
    tol = max(cfg.jump_min_m, 2.0 * cfg.size_range_sigma * centre_m)
    front = centre_m - R
    absent = hidden = False
    seen: list[tuple[float, float]] = []
    for k in idx:
        if occluder.first <= k <= occluder.last:
            continue
        if points.empty[k]:
            if front + tol < max_range_m:
                absent = True  # the laser would have reached the body
            continue
        if not points.hit[k] or points.dist_m[k] <= occluder.surface_m + jump:
            continue
        t = float(points.dist_m[k])
        if t > centre_m + tol:
            absent = True
        elif t < front - tol:
            hidden = True  # something else in between
        else:
            sup = laser_support(points, float(points.angle_rad[k]), cfg)
            if sup is None or sup.score <= cfg.wall_support:
                absent = True
            elif sup.score < 1.0:
                hidden = True
            else:
                seen.append((t, float(d_ang[k])))
    if seen:
        t, delta = min(seen)
        s = t * math.sin(delta)
        return BODY_SEEN, t * math.cos(delta) + math.sqrt(max(R * R - s * s, 0.0))
    if absent and not hidden:
        return BODY_ABSENT, None
    return BODY_HIDDEN, None


def _gauss(x: float, sigma: float) -> float:
    return math.exp(-0.5 * (x / sigma) ** 2)


def detection_to_map(
    robot_pose: Pose2,
    bearing_rad: float,
    range_m: float,
    sigma_bearing_rad: float,
    sigma_range_m: float,
    pose_cov: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Map-frame position (2,) and 2×2 covariance of a target at (range, bearing) from a robot.

    The polar covariance diag(σr², σb²) goes through the polar→Cartesian Jacobian and the robot
    rotation; an optional 3×3 (x, y, θ) robot pose covariance adds its own Jacobian term.
    """
    c, s = math.cos(bearing_rad), math.sin(bearing_rad)
    ct, st = math.cos(robot_pose.theta_rad), math.sin(robot_pose.theta_rad)
    rot = np.array([[ct, -st], [st, ct]])
    local = np.array([range_m * c, range_m * s])
    offset = rot @ local
    xy = np.array([robot_pose.x_m, robot_pose.y_m]) + offset
    j_polar = rot @ np.array([[c, -range_m * s], [s, range_m * c]])
    cov = j_polar @ np.diag([sigma_range_m**2, sigma_bearing_rad**2]) @ j_polar.T
    if pose_cov is not None:
        j_pose = np.array([[1.0, 0.0, -offset[1]], [0.0, 1.0, offset[0]]])
        cov = cov + j_pose @ np.asarray(pose_cov, dtype=np.float64) @ j_pose.T
    return xy, 0.5 * (cov + cov.T)


@dataclass(frozen=True, slots=True)
class RangeEvidence:
    """What the laser says about one marker candidate.

    ``dist_m``: the marker's distance from the camera (None: unknown), ``sigma_range_m`` its σ,
    ``size_score`` how well the apparent size fits that distance, ``support`` how well the laser
    return fits a robot carrying the marker, ``branch`` which case applied (for diagnostics):
    ``"laser"`` (the laser range, checked for a robot-like return), ``"occluded-seen"``,
    ``"occluded-hidden"``, ``"occluded-absent"``, ``"occluded-wall"`` (the laser hits something
    nearer than the marker looks, see :func:`range_evidence`), ``"empty"`` (the laser sees
    nothing that way), ``"none"`` (no laser beam that way).
    """

    dist_m: float | None
    sigma_range_m: float
    size_score: float
    support: float
    branch: str


def range_evidence(
    points: ScanPoints | None,
    scan: LaserScan | None,
    bearing_rad: float,
    window_rad: float,
    size_range_m: float,
    cfg: MarkerConfig,
) -> RangeEvidence:
    """Range and laser plausibility of a candidate at ``bearing_rad`` (camera, robot axes) whose
    apparent size puts it ``size_range_m`` away.

    * Laser return at about that range, or farther: the laser range (the body's surface plus
      ``body_radius_m``); a return farther than the size implies keeps the candidate low (a big
      blob, a printed marker on a far wall); the return must look like a robot
      (:func:`laser_support`): a poster on a wall gets ``wall_support``.
    * Laser return nearer than the size implies by more than ``occluder_margin`` (log): an
      occluder, e.g. a teammate, hides the marker's robot from the laser but not the marker above
      it from the camera. If the occluder is a long surface (a wall) the marker cannot stand
      behind it: ``wall_support``. Else beams past the occluder may show the body
      (:func:`body_behind_occluder`): its laser range; nothing there, ``absent_support``; all
      hidden, the size-implied range with σ ``size_range_sigma`` × range and
      ``hidden_support``.
    """
    sigma0 = cfg.sigma_range_m
    surface = median_range(points, bearing_rad, window_rad) if points is not None else None
    if points is None or surface is None:
        if points is not None and scan is not None and _covers(scan, bearing_rad):
            d = np.abs((points.beam_rad - bearing_rad + math.pi) % (2.0 * math.pi) - math.pi)
            k = int(np.argmin(d))
            if points.empty[k]:
                # The laser looks that way and sees nothing: the robot's front must lie beyond
                # its range (a marker-sized blob on a wall just out of range looks nearer).
                short = scan.max_range_m - (size_range_m - cfg.body_radius_m)
                score = _gauss(max(short, 0.0), cfg.size_range_sigma * size_range_m)
                return RangeEvidence(None, sigma0, score, 1.0, "empty")
        return RangeEvidence(None, sigma0, 1.0, 1.0, "none")
    laser = surface + cfg.body_radius_m
    e = math.log(size_range_m / laser)
    sup = laser_support(points, bearing_rad, cfg, 2.0 * window_rad)
    if e <= cfg.occluder_margin:
        support = sup.score if sup is not None else 1.0
        return RangeEvidence(laser, sigma0 + 0.01 * laser, _gauss(e, cfg.size_tolerance), support,
                             "laser")
    sized = sigma0 + cfg.size_range_sigma * size_range_m
    if sup is not None and sup.score <= cfg.wall_support:
        return RangeEvidence(size_range_m, sized, 1.0, cfg.wall_support, "occluded-wall")
    if sup is None:
        return RangeEvidence(size_range_m, sized, 1.0, cfg.hidden_support, "occluded-hidden")
    max_range = scan.max_range_m if scan is not None else math.inf
    seen, body = body_behind_occluder(points, bearing_rad, size_range_m, sup, cfg, max_range)
    if seen == BODY_SEEN and body is not None:
        return RangeEvidence(body, sigma0 + 0.01 * body, 1.0, 1.0, "occluded-seen")
    if seen == BODY_ABSENT:
        return RangeEvidence(size_range_m, sized, 1.0, cfg.absent_support, "occluded-absent")
    return RangeEvidence(size_range_m, sized, 1.0, cfg.hidden_support, "occluded-hidden")


class MarkerDetector:
    """Finds marker candidates in BGR frames and turns them into robot-frame detections."""

    def __init__(self, camera: CameraModel | None = None, config: MarkerConfig | None = None):
        self.camera = camera or CameraModel()
        self.config = config or MarkerConfig()

    def blobs(self, bgr: NDArray[np.uint8]) -> list[Blob]:
        """Image-only candidates (no geometry check)."""
        return find_blobs(threshold_marker(bgr, self.config), self.config)

    def size_range(self, blob: Blob, focal_px: float) -> float:
        """Camera distance (m) implied by the blob's apparent size: the geometric mean of the
        height's and the width's, or the nearer of the two when they disagree by more than
        ``size_agreement`` (log): a partly hidden or cut-off marker only looks smaller."""
        cfg = self.config
        by_h = focal_px * cfg.height_m / max(blob.height_px, 1)
        by_w = focal_px * cfg.width_m / max(blob.width_px, 1)
        if abs(math.log(by_h / by_w)) > cfg.size_agreement:
            return min(by_h, by_w)
        return math.sqrt(by_h * by_w)

    def _expected_row(self, dist_m: float, tilt_rad: float, f: float) -> float:
        rel = self.config.centre_height_m - self.camera.height_m
        return self.camera.cy_px - f * math.tan(math.atan2(rel, dist_m) - tilt_rad)

    def detect(
        self,
        bgr: NDArray[np.uint8],
        pan_rad: float,
        zoom: float = 0.0,
        scan: LaserScan | None = None,
        stamp_s: float = 0.0,
        max_range_m: float = 8.0,
        tilt_rad: float = 0.0,
    ) -> DetectionSet:
        """All plausible markers in one frame taken at this pan/tilt (rad) and zoom ([0, 1]).

        Confidence = shape (fill, solidity, aspect) × size consistency × row consistency ×
        laser support, at the laser range when the scan gives one (the range is then reported),
        else at the range implied by the apparent size (range reported as None); a laser that
        looks that way and sees nothing within its range rules out near, large-looking
        candidates. A laser return that is part of a long wall cuts the confidence (a poster);
        one much nearer than the apparent size implies is an occluder: the size-implied range
        is reported then, with a larger σ (see :func:`range_evidence`).
        """
        return self.detect_blobs(
            self.blobs(bgr), pan_rad, zoom, scan, stamp_s, max_range_m, tilt_rad
        )

    def detect_blobs(
        self,
        blobs: list[Blob],
        pan_rad: float,
        zoom: float = 0.0,
        scan: LaserScan | None = None,
        stamp_s: float = 0.0,
        max_range_m: float = 8.0,
        tilt_rad: float = 0.0,
    ) -> DetectionSet:
        """The geometric half of :meth:`detect`: candidates already found in the image."""
        cfg, cam = self.config, self.camera
        f = cam.focal_px(zoom)
        mount = cam.mount
        found: list[Detection] = []
        points = ScanPoints.from_scan(scan, mount) if scan is not None and blobs else None
        for b in blobs:
            bearing_cam = cam.column_bearing(b.u_px, pan_rad, zoom)
            size_range = self.size_range(b, f)
            window = min(0.3 * b.width_px / f, cfg.max_beam_window_rad)
            ev = range_evidence(points, scan, bearing_cam, window, size_range, cfg)
            dist, sigma_r, size_score, support = ev.dist_m, ev.sigma_range_m, ev.size_score, ev.support
            at = dist if dist is not None else size_range
            expected_h = f * cfg.height_m / at
            row_err = (b.v_px - self._expected_row(at, tilt_rad, f)) / max(expected_h, 2.0)
            aspect_err = math.log((b.width_px / b.height_px) / (cfg.width_m / cfg.height_m))
            shape = b.shape_score * _gauss(aspect_err, cfg.aspect_tolerance)
            conf = shape * size_score * support * _gauss(row_err, cfg.row_tolerance)
            if conf < cfg.min_confidence:
                continue
            sigma_b = math.hypot((cfg.sigma_pixel + 0.05 * b.width_px) / f, cfg.sigma_pan_rad)
            if dist is None:
                found.append(Detection(bearing_cam, None, conf, sigma_b, cfg.sigma_range_m))
                continue
            x = mount.x_m + dist * math.cos(bearing_cam)
            y = mount.y_m + dist * math.sin(bearing_cam)
            found.append(Detection(math.atan2(y, x), math.hypot(x, y), conf, sigma_b, sigma_r))
        found.sort(key=lambda d: d.confidence, reverse=True)
        return DetectionSet(
            stamp_s=stamp_s,
            detections=tuple(found[: cfg.max_candidates]),
            camera_pan_rad=wrap_angle(mount.theta_rad + pan_rad),
            fov_rad=cam.hfov_rad(zoom),
            max_range_m=max_range_m,
        )
