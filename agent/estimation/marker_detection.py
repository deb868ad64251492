"""Evader detection: a salient colour marker found in camera frames, ranged by the laser.

Pipeline per frame (≈1 ms at 320×240): HSV threshold → opening/closing → external contours →
shape filters (area, aspect, fill ratio, solidity) → geometric plausibility (apparent size
and image row against the marker's known size and height, at the laser range when there is
one) → several candidates, each with a confidence in [0, 1].

Geometry is the pinhole model: a pixel column ``u`` (pixel centres at integer ``u``) looks
along ``bearing = pan − atan((u − cx)/f)`` with ``cx = (width − 1)/2`` and ``f`` the focal
length in pixels, from the horizontal field of view at zoom 0 and the optical zoom ratio.
Bearings are CCW-positive in the robot frame; :class:`~agent.core.types.Detection` values are
expressed from the robot origin (the camera mount offset is removed once the range is known).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.core.types import BeamFlag, Detection, DetectionSet, LaserScan, Pose2, wrap_angle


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
    of the (at most ``max_beams``) valid beams closest in angle within ``half_width_rad``
    (the nearest beam if none is that close but one lies within twice the window); None when
    no valid beam looks that way.
    """
    cam = camera_mount or Pose2(0.0, 0.0, 0.0)
    r = np.asarray(scan.ranges_m, dtype=np.float64)
    valid = np.isfinite(r) & (r > 0.0) & (r < scan.max_range_m)
    if scan.flags is not None:
        valid &= np.asarray(scan.flags) == BeamFlag.OK
    if not valid.any():
        return None
    m = scan.mount
    a = m.theta_rad + scan.bearings_rad[valid]
    x = m.x_m + r[valid] * np.cos(a) - cam.x_m
    y = m.y_m + r[valid] * np.sin(a) - cam.y_m
    d_ang = np.abs((np.arctan2(y, x) - bearing_rad + math.pi) % (2.0 * math.pi) - math.pi)
    dist = np.hypot(x, y)
    order = np.argsort(d_ang)
    inside = order[d_ang[order] <= half_width_rad][:max_beams]
    if inside.size == 0:
        if d_ang[order[0]] > 2.0 * half_width_rad:
            return None
        inside = order[:1]
    return float(np.median(dist[inside]))


def _covers(scan: LaserScan, bearing_rad: float) -> bool:
    """Whether the scan has a beam pointing at ``bearing_rad`` (robot frame) from its mount."""
    rel = wrap_angle(bearing_rad - scan.mount.theta_rad - scan.angle_min_rad)
    span = scan.angle_increment_rad * (len(scan.ranges_m) - 1)
    return 0.0 <= rel % (2.0 * math.pi) <= span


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


class MarkerDetector:
    """Finds marker candidates in BGR frames and turns them into robot-frame detections."""

    def __init__(self, camera: CameraModel | None = None, config: MarkerConfig | None = None):
        self.camera = camera or CameraModel()
        self.config = config or MarkerConfig()

    def blobs(self, bgr: NDArray[np.uint8]) -> list[Blob]:
        """Image-only candidates (no geometry check)."""
        return find_blobs(threshold_marker(bgr, self.config), self.config)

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

        Confidence = shape (fill, solidity, aspect) × size consistency × row consistency, at the
        laser range when the scan gives one (the range is then reported), else at the range
        implied by the apparent height (range reported as None); a laser that looks that way
        and sees nothing within its range rules out near, large-looking candidates.
        """
        cfg, cam = self.config, self.camera
        f = cam.focal_px(zoom)
        mount = cam.mount
        found: list[Detection] = []
        for b in self.blobs(bgr):
            bearing_cam = cam.column_bearing(b.u_px, pan_rad, zoom)
            half_w = 0.5 * b.width_px / f
            surface = (
                range_from_scan(
                    scan, bearing_cam, mount, min(0.6 * half_w, cfg.max_beam_window_rad)
                )
                if scan is not None
                else None
            )
            laser = surface + cfg.body_radius_m if surface is not None else None
            size_range = f * cfg.height_m / max(b.height_px, 1)
            if laser is not None:
                size_score = _gauss(math.log(size_range / laser), cfg.size_tolerance)
            elif scan is not None and _covers(scan, bearing_cam) and size_range < scan.max_range_m:
                # The laser looks that way and sees nothing: the target is beyond its range.
                size_score = _gauss(math.log(size_range / scan.max_range_m), cfg.size_tolerance)
            else:
                size_score = 1.0
            dist = laser if laser is not None else size_range
            expected_h = f * cfg.height_m / dist
            row_err = (b.v_px - self._expected_row(dist, tilt_rad, f)) / max(expected_h, 2.0)
            aspect_err = math.log((b.width_px / b.height_px) / (cfg.width_m / cfg.height_m))
            shape = b.shape_score * _gauss(aspect_err, cfg.aspect_tolerance)
            conf = shape * size_score * _gauss(row_err, cfg.row_tolerance)
            if conf < cfg.min_confidence:
                continue
            sigma_b = math.hypot((cfg.sigma_pixel + 0.05 * b.width_px) / f, cfg.sigma_pan_rad)
            if laser is None:
                found.append(Detection(bearing_cam, None, conf, sigma_b, cfg.sigma_range_m))
                continue
            x = mount.x_m + laser * math.cos(bearing_cam)
            y = mount.y_m + laser * math.sin(bearing_cam)
            found.append(
                Detection(
                    math.atan2(y, x),
                    math.hypot(x, y),
                    conf,
                    sigma_b,
                    cfg.sigma_range_m + 0.01 * laser,
                )
            )
        found.sort(key=lambda d: d.confidence, reverse=True)
        return DetectionSet(
            stamp_s=stamp_s,
            detections=tuple(found[: cfg.max_candidates]),
            camera_pan_rad=wrap_angle(mount.theta_rad + pan_rad),
            fov_rad=cam.hfov_rad(zoom),
            max_range_m=max_range_m,
        )
