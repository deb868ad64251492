"""The evader estimate: the one place the agent keeps the evader's state (eq. 3's x^e).

Two parts, updated from the same reports: the latest sighting in the team frame (own
detections at once, teammates' reports as they arrive, newest stamp wins) with its covariance
(m^2, row-major) and observer, for capture and for pointing the camera; and the track the
policies predict with, folded in the belief's frame order (:func:`track`): the last detection
and the velocity v^e from successive detections (exponentially smoothed finite differences,
zero after a gap of :data:`VELOCITY_GAP_S`; ours), or, with the tracker on (``game.tracking``),
the JPDAF evader track's own or a teammate's (:func:`tracked`). The belief grid
(:mod:`agent.estimation.belief`) carries the probability of where the evader is now.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from agent.types import Point, RobotId

VELOCITY_GAIN = 0.25  # smoothing of the finite differences: about four detections' memory
VELOCITY_GAP_S = 1.5  # detections farther apart than this say nothing of the velocity


@dataclass(frozen=True, slots=True)
class EvaderEstimate:
    """The latest evader sighting (team frame); ``position`` None until the first one."""

    position: Point | None = None
    stamp_s: float = -math.inf
    observer: RobotId | None = None
    covariance: tuple[float, float, float, float] | None = None
    detected_s: float = -math.inf  # the track: the last detection folded (time order) ...
    detected_at: Point | None = None
    velocity: Point = (0.0, 0.0)  # ... and the velocity estimated from the detections (m/s)

    def seen_by(self, me: RobotId, now: float, within_s: float) -> Point | None:
        """The position when ``me`` saw the evader within ``within_s`` of ``now``, else None."""
        if self.position is not None and self.observer == me and now - self.stamp_s <= within_s:
            return self.position
        return None


def sighted(
    est: EvaderEstimate,
    position: Point,
    stamp_s: float,
    observer: RobotId,
    covariance: tuple[float, float, float, float] | None,
    newer_only: bool = True,
) -> EvaderEstimate:
    """The estimate after a sighting; older ones are ignored (``newer_only``: a sighting of the
    same stamp does not replace the one held, as for teammates' reports)."""
    if est.position is not None and (stamp_s < est.stamp_s or (newer_only and stamp_s == est.stamp_s)):
        return est
    return replace(est, position=position, stamp_s=stamp_s, observer=observer, covariance=covariance)


def tracked(
    est: EvaderEstimate,
    position: Point,
    stamp_s: float,
    observer: RobotId,
    covariance: tuple[float, float, float, float] | None,
    velocity: Point,
    newer_only: bool = True,
) -> EvaderEstimate:
    """The estimate after a tracker's evader state (position m, velocity m/s, at its last
    detection ``stamp_s``): the sighting and the track at once; older ones are ignored."""
    est = sighted(est, position, stamp_s, observer, covariance, newer_only)
    if est.stamp_s != stamp_s or est.position != position or stamp_s < est.detected_s:
        return est  # an older or same-stamp report than the one held (``newer_only``)
    return replace(est, detected_s=stamp_s, detected_at=position, velocity=velocity)


def track(est: EvaderEstimate, detections: list[tuple[float, Point]]) -> EvaderEstimate:
    """The track after detections (stamp s, position m) in fold order; a detection no newer
    than the last one is left out."""
    det_s, det_at, vel = est.detected_s, est.detected_at, est.velocity
    for stamp_s, pos in detections:
        if stamp_s > det_s:
            vel = _velocity(vel, det_at, det_s, pos, stamp_s)
            det_s, det_at = stamp_s, pos
    if det_s == est.detected_s:
        return est
    return replace(est, detected_s=det_s, detected_at=det_at, velocity=vel)


def _velocity(vel: Point, before: Point | None, before_s: float, now: Point, now_s: float) -> Point:
    """Exponentially smoothed finite difference of two detections (m/s)."""
    dt = now_s - before_s
    if before is None or dt > VELOCITY_GAP_S:
        return 0.0, 0.0
    a = VELOCITY_GAIN
    return (
        (1.0 - a) * vel[0] + a * (now[0] - before[0]) / dt,
        (1.0 - a) * vel[1] + a * (now[1] - before[1]) / dt,
    )
