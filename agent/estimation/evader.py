"""The evader estimate: where the evader was last detected, by whom, when, how sure.

The latest marker sighting in the team frame (own detections at once, teammates' reports as
they arrive, newest stamp wins) with its covariance (m^2, row-major). The belief grid
(:mod:`agent.estimation.belief`) carries the probability of where the evader is now and the
velocity the policies predict with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agent.types import Point, RobotId


@dataclass(frozen=True, slots=True)
class EvaderEstimate:
    """The latest evader sighting (team frame); ``position`` None until the first one."""

    position: Point | None = None
    stamp_s: float = -math.inf
    observer: RobotId | None = None
    covariance: tuple[float, float, float, float] | None = None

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
    return EvaderEstimate(position, stamp_s, observer, covariance)
