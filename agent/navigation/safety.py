"""Safety rules applied to every velocity command, as pure functions.

Order: driver faults stop the robot; limits clamp; the laser's forward clearance caps the
speed so the robot can always stop before a wall; a time-to-contact check against the
teammates' shared poses and velocities stops the robot before it reaches another one.
The robot that gives way looks further ahead: the one going round another on a limit cycle
gives way to it, the one it goes round keeps its course, and otherwise the lower-id pursuer
has priority (ours; the dynamic-role limit cycles of the coordination layer keep robots from
getting there).
"""

from __future__ import annotations

import math

from agent.config import RobotConfig
from agent.protocol.messages import RobotState
from agent.types import Pose2, RobotId, Role

STOP_CLEARANCE_M = 0.4
CLEARANCE_GAIN_PER_S = 1.0
CONTACT_MARGIN_M = 0.06
YIELD_HORIZON_S = 1.5
PRIORITY_HORIZON_S = 0.6


def clamp(v: float, w: float, limits: RobotConfig) -> tuple[float, float]:
    """Clamp to the base's speed and turn-rate limits."""
    return (
        max(-limits.max_v_mps, min(limits.max_v_mps, v)),
        max(-limits.max_w_radps, min(limits.max_w_radps, w)),
    )


def time_to_contact(
    a: Pose2, va: float, b: Pose2, vb: float, contact_m: float
) -> float:
    """Seconds until two robots moving straight at constant speed come within ``contact_m``
    (0 if already there and closing, inf if never)."""
    px, py = b.x_m - a.x_m, b.y_m - a.y_m
    ux = vb * math.cos(b.theta_rad) - va * math.cos(a.theta_rad)
    uy = vb * math.sin(b.theta_rad) - va * math.sin(a.theta_rad)
    c = px * px + py * py - contact_m * contact_m
    bq = px * ux + py * uy
    if c <= 0.0:
        return 0.0 if bq < 0.0 else math.inf
    aq = ux * ux + uy * uy
    disc = bq * bq - aq * c
    if aq < 1e-12 or bq >= 0.0 or disc < 0.0:
        return math.inf
    return (-bq - math.sqrt(disc)) / aq


def has_priority(a: RobotId, b: RobotId) -> bool:
    """Whether ``a`` keeps its course when it meets ``b`` (pursuers: lower id first)."""
    return a < b


def gate(
    v: float,
    w: float,
    *,
    pose: Pose2,
    me: RobotId,
    peers: list[RobotState],
    front_clearance_m: float,
    limits: RobotConfig,
    faults: bool,
    avoiding: RobotId | None = None,
) -> tuple[float, float]:
    """The command actually sent to the base (m/s, rad/s); ``avoiding`` is the robot this
    one is going round, if any."""
    if faults:
        return 0.0, 0.0
    v, w = clamp(v, w, limits)
    if v > 0.0:
        v = min(v, max(0.0, CLEARANCE_GAIN_PER_S * (front_clearance_m - STOP_CLEARANCE_M)))
    contact = 2.0 * limits.radius_m + CONTACT_MARGIN_M
    for p in peers:
        if v <= 0.0:
            break
        if me.role is Role.PURSUER and p.sender.role is Role.EVADER:
            continue  # closing in on the evader is the point; capture comes before contact
        if p.sender == avoiding:
            horizon = YIELD_HORIZON_S
        elif p.avoiding == me or has_priority(me, p.sender):
            horizon = PRIORITY_HORIZON_S
        else:
            horizon = YIELD_HORIZON_S
        if time_to_contact(pose, v, p.pose, p.v_mps, contact) < horizon:
            v = 0.0
    return v, w
