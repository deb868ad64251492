"""What a sensor could have seen this scan: the detection probability's geometry.

A track outside a sensor's field of view or range, or behind a nearer laser return, cannot be
detected; it is then only predicted, never counted as missed, and it takes no part in that
scan's association (its p_D is 0). That is how the evader is kept through an occlusion by the
motion model, and why a person passing in front of it does not drag its track along.

:class:`LaserView` holds the scan's geometry in the team frame; :class:`CameraView` the
camera's optical axis, field of view and range, with the laser's ranges for its line of sight
(the camera looks over the same floor the laser sweeps). Both are frozen; ``visible`` is
vectorised over points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.types import BeamFlag, DetectionSet, LaserScan, Pose2

_MIN_RANGE_M = 0.05  # nearer than this, a point is on the sensor itself


@dataclass(frozen=True, slots=True)
class LaserView:
    """A laser scan's sensor pose (team frame) and ranges; no-return beams hold ``inf``."""

    stamp_s: float
    x_m: float
    y_m: float
    theta_rad: float
    angle_min_rad: float
    angle_increment_rad: float
    ranges_m: NDArray[np.float64]  # read-only
    max_range_m: float

    def visible(
        self, points: NDArray[np.float64], radius_m: float, slack_m: NDArray[np.float64] | float,
        edge_rad: float, core: float = 0.6, min_clear: float = 0.5,
    ) -> NDArray[np.bool_]:
        """Which bodies of radius ``radius_m`` centred on ``points`` (k, 2) the scan could have
        seen: inside the field of view (``edge_rad`` in from its edges) and range, and at least
        ``min_clear`` of the beams within ``core`` of the body's angular half-width reaching its
        near surface less ``slack_m`` (per point: the caller adds the track's uncertainty
        along the beam). Only the core counts: a beam grazing past a body's edge reaches the
        wall behind it whether or not something stands in front."""
        ok, r, b = self._in_view(points, edge_rad)
        n = len(self.ranges_m)
        if not ok.any():
            return ok
        half = core * np.arcsin(np.clip(radius_m / np.maximum(r, radius_m), 0.0, 1.0))
        lo = np.clip(np.ceil((b - half) / self.angle_increment_rad), 0, n - 1).astype(np.intp)
        hi = np.clip(np.floor((b + half) / self.angle_increment_rad), 0, n - 1).astype(np.intp)
        hi = np.maximum(hi, lo)  # at least the beam nearest the centre
        width = int((hi - lo).max()) + 1
        idx = lo[:, None] + np.arange(width)[None, :]
        in_window = idx <= hi[:, None]
        seen = self.ranges_m[np.minimum(idx, n - 1)]
        surface = (r - radius_m - np.asarray(slack_m, dtype=np.float64))[:, None]
        frac = ((seen >= surface) & in_window).sum(axis=1) / in_window.sum(axis=1)
        clear = frac >= min_clear
        return ok & clear

    def _in_view(
        self, points: NDArray[np.float64], edge_rad: float
    ) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
        """Which points lie in the field of view and range, their ranges and their bearings
        from the first beam (rad)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        dx, dy = pts[:, 0] - self.x_m, pts[:, 1] - self.y_m
        r = np.hypot(dx, dy)
        b = np.mod(np.arctan2(dy, dx) - self.theta_rad - self.angle_min_rad, 2.0 * math.pi)
        span = self.angle_increment_rad * (len(self.ranges_m) - 1)
        ok = (b >= edge_rad) & (b <= span - edge_rad) & (r > _MIN_RANGE_M) & (r <= self.max_range_m)
        return ok, r, b


@dataclass(frozen=True, slots=True)
class CameraView:
    """A camera frame's optical axis (team frame), half field of view and range; the line of
    sight is checked against ``line_of_sight``'s ranges where that scan covers the bearing."""

    stamp_s: float
    x_m: float
    y_m: float
    axis_rad: float
    half_fov_rad: float
    max_range_m: float
    line_of_sight: LaserView | None = None

    def visible(
        self, points: NDArray[np.float64], radius_m: float, slack_m: NDArray[np.float64] | float,
        edge_rad: float, core: float = 0.6, min_clear: float = 0.5,
    ) -> NDArray[np.bool_]:
        """Which bodies centred on ``points`` (k, 2) the camera could have seen (see
        :meth:`LaserView.visible` for the arguments)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(pts) == 0:
            return np.zeros(0, dtype=bool)
        dx, dy = pts[:, 0] - self.x_m, pts[:, 1] - self.y_m
        r = np.hypot(dx, dy)
        off = np.abs(np.mod(np.arctan2(dy, dx) - self.axis_rad + math.pi, 2.0 * math.pi) - math.pi)
        ok = (off <= self.half_fov_rad - edge_rad) & (r > _MIN_RANGE_M) & (r <= self.max_range_m)
        los = self.line_of_sight
        if los is None or not ok.any():
            return ok
        # where the scan covers the bearing it decides; elsewhere the camera sees for itself
        in_scan = los._in_view(pts, 0.0)[0]
        check = ok & in_scan
        if not check.any():
            return ok
        out = ok.copy()
        slack = np.broadcast_to(np.asarray(slack_m, dtype=np.float64), ok.shape)[check]
        out[check] = los.visible(pts[check], radius_m, slack, 0.0, core, min_clear)
        return out


def laser_view(scan: LaserScan, pose: Pose2) -> LaserView:
    """The view of ``scan`` taken at robot pose ``pose`` (team frame). Beams flagged other
    than OK (no return, dazzle) see through to the range limit; beams flagged ROBOT (a
    teammate) still block the view."""
    sensor = pose.compose(scan.mount)
    r = np.array(scan.ranges_m, dtype=np.float64)
    if scan.flags is not None:
        f = np.asarray(scan.flags)
        r[(f != BeamFlag.OK) & (f != BeamFlag.ROBOT)] = np.inf
    r[~np.isfinite(r) | (r <= 0.0) | (r >= scan.max_range_m)] = np.inf
    r.flags.writeable = False
    return LaserView(scan.stamp_s, sensor.x_m, sensor.y_m, sensor.theta_rad, scan.angle_min_rad,
                     scan.angle_increment_rad, r, scan.max_range_m)


def camera_view(detections: DetectionSet, pose: Pose2, line_of_sight: LaserView | None = None) -> CameraView:
    """The view of one camera frame's detection set (its pan is in the robot frame) from
    robot pose ``pose``; ``line_of_sight`` the laser view of the same tick, if any."""
    return CameraView(detections.stamp_s, pose.x_m, pose.y_m, pose.theta_rad + detections.camera_pan_rad,
                      0.5 * detections.fov_rad, detections.max_range_m, line_of_sight)
