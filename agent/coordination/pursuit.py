"""Capture geometry of the paper (section III.B): the circle C and the capture criterion.

C = q^e + r_s e^{i theta} (eq. 6). Move To Destination sends a pursuer straight at the point
q* = q^e_{k+1} + r e^{i theta*} of C (eq. 10); with theta* the bearing from the evader to the
pursuer (the paper fixes theta* by measuring range and bearing), q* is the point of C closest
to the pursuer, so the straight segment to it is the shortest way into the safe region.
:func:`circle_slots` spreads n points evenly over C for the assigned policy (ours).
"""

from __future__ import annotations

import math

from agent.types import Point


def capture_point(evader: Point, pursuer: Point, radius_m: float) -> Point:
    """Eq. (10) with theta* = bearing from the evader to the pursuer."""
    dx, dy = pursuer[0] - evader[0], pursuer[1] - evader[1]
    d = math.hypot(dx, dy)
    if d < 1e-9:
        return evader
    return evader[0] + radius_m * dx / d, evader[1] + radius_m * dy / d


def circle_slots(evader: Point, radius_m: float, n: int, phi_rad: float) -> list[Point]:
    """``n`` points evenly spaced on the circle of ``radius_m`` around ``evader``, slot 0 at
    angle ``phi_rad`` (rad, CCW from +x)."""
    return [
        (evader[0] + radius_m * math.cos(phi_rad + 2.0 * math.pi * k / n),
         evader[1] + radius_m * math.sin(phi_rad + 2.0 * math.pi * k / n))
        for k in range(n)
    ]


def is_captured(evader: Point, pursuer: Point, capture_radius_m: float) -> bool:
    """The paper's capture criterion: d <= r_s."""
    return math.hypot(pursuer[0] - evader[0], pursuer[1] - evader[1]) <= capture_radius_m
