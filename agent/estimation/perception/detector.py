"""Marker detection: image candidates checked against the laser, as robot-frame detections.

Pipeline per frame: blobs of the marker's colour and shape (:mod:`.markers`) → geometric
plausibility (apparent size and image row against the marker's known size and height, at the
laser range when there is one) → laser support (:mod:`.laser_support`) → several candidates,
each with a confidence in [0, 1] (:class:`MarkerDetector`). Only the image and the robot's own
scan are used. :func:`detection_to_map` puts one detection into the map frame, with its
covariance.

Geometry is the pinhole model (:class:`~agent.types.CameraModel`): a pixel column ``u`` (pixel
centres at integer ``u``) looks along ``bearing = pan − atan((u − cx)/f)`` with
``cx = (width − 1)/2`` and ``f`` the focal length in pixels, from the horizontal field of view
at zoom 0 and the optical zoom ratio. Bearings are CCW-positive in the robot frame;
:class:`~agent.types.Detection` values are expressed from the robot origin (the camera mount
offset is removed once the range is known).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agent.estimation.perception.laser_support import ScanPoints, range_evidence
from agent.estimation.perception.markers import (
    Blob,
    MarkerConfig,
    blob_shape_score,
    find_blobs,
    row_score,
    size_range_m,
    threshold_marker,
)
from agent.types import CameraModel, Detection, DetectionSet, LaserScan, Pose2, wrap_angle


class MarkerDetector:
    """Finds marker candidates in BGR frames and turns them into robot-frame detections."""

    def __init__(self, camera: CameraModel | None = None, config: MarkerConfig | None = None):
        self.camera = camera or CameraModel()
        self.config = config or MarkerConfig()

    def blobs(self, bgr: NDArray[np.uint8]) -> list[Blob]:
        """Image-only candidates (no geometry check)."""
        return find_blobs(threshold_marker(bgr, self.config), self.config)

    def size_range(self, blob: Blob, focal_px: float) -> float:
        """Camera distance (m) implied by the blob's apparent size (:func:`size_range_m`)."""
        return size_range_m(blob, focal_px, self.config)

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
            shape = blob_shape_score(b, cfg)
            conf = shape * size_score * support * row_score(b, cam, cfg, at, tilt_rad, f)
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
