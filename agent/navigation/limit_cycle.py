"""Collision Avoidance on limit cycles: the paper's section III.B.2-3, eq. (11)-(19).

* **The cycle** (eq. 11, 15, 17): in coordinates relative to the obstacle's centre,
  ``x' = lambda (sigma y + eps x (r^2 - x^2 - y^2))``, ``y' = lambda (-sigma x + eps y (r^2 - ...))``;
  sigma = +1 turns clockwise, -1 counter-clockwise. ``V = x^2 + y^2`` (eq. 12) grows inside the
  circle of radius r and shrinks outside (eq. 13), so every trajectory winds onto it.
  Ours: ``lambda = v / r`` so the tangential speed on the circle is the robot's speed, and
  ``eps = 1 / (r^2 + V)`` (the paper leaves eps free): the flow points at most 45 degrees
  inward far from the obstacle and at most 45 degrees outward near its centre, instead of the
  cubic radial term swamping the turn.
* **Direction** (eq. 16-17): ``rho`` is the signed distance from the obstacle to the line from
  the avoiding robot to its destination, positive on the right of the direction of travel;
  rho > 0 gives sigma = +1 (clockwise: pass the obstacle on its left). Ours: within a dead
  band the previous sigma is kept (hysteresis, no chattering when the obstacle sits on the
  line), else clockwise.
* **Controller** (eq. 18-19): the field is rotation-symmetric, so eq. (18)'s frame rotation
  drops out and only the obstacle's translation enters, as a feed-forward velocity ``u``:
  the desired velocity is ``f + u``, ``v = |f + u|`` (clipped to the robot's limit, and
  scaled by cos^2 of the heading error) and the turn rate is eq. (19)'s curvature term
  ``(x' y'' - y' x'') / (x'^2 + y'^2)`` along the flow, plus a proportional heading feedback
  (ours) because a real base is never exactly on the flow.
* **Roles** (the dynamic role rule of section III.B.3, made explicit; ours where the paper is
  silent): robot A *obstructs* robot B when A lies ahead of B and B, moving along its way,
  would come within the cycle radius of A within a short horizon. The obstructed robot switches
  to Collision Avoidance around the obstructing one, which keeps its Move To Destination as
  the dynamic obstacle (and, once the other avoids it, is not obstructed by it). When each
  obstructs the other, the one already avoiding keeps avoiding; otherwise the one farther
  from its destination avoids, ties to the higher id. Roles are re-evaluated every tick from
  the shared states, so they swap when the obstruction reverses. Where walls leave no room
  for a cycle, the avoiding robot steps aside to a spot off the other's way and waits
  (:func:`give_way_spot`, ours).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.types import Point, Pose2, RobotId, wrap_angle

RHO_DEADBAND_M = 0.15
HORIZON_S = 2.5
TIE_M = 0.5


@dataclass(frozen=True, slots=True)
class Avoidance:
    """An active Collision Avoidance action.

    ``obstacle`` is the robot avoided (None for a static obstacle at ``centre``); ``sigma``
    +1 clockwise, -1 counter-clockwise; ``radius_m`` the cycle's radius r. ``spot`` is where
    the robot waits when walls leave no room for the cycle (see :func:`give_way_spot`).
    """

    obstacle: RobotId | None
    centre: Point
    sigma: int
    radius_m: float
    since_s: float
    spot: Point | None = None


def rho(robot: Point, destination: Point, obstacle: Point) -> float:
    """Eq. (16): signed distance (m) of ``obstacle`` from the line robot -> destination,
    positive on the right of the direction of travel (alpha, beta = dy, -dx)."""
    dx, dy = destination[0] - robot[0], destination[1] - robot[1]
    norm = math.hypot(dx, dy)
    if norm < 1e-9:
        return 0.0
    alpha, beta = dy, -dx
    gamma = -(alpha * robot[0] + beta * robot[1])
    return (alpha * obstacle[0] + beta * obstacle[1] + gamma) / norm


def choose_sigma(rho_m: float, previous: int | None = None, deadband_m: float = RHO_DEADBAND_M) -> int:
    """Eq. (17)'s rho/|rho|, with a dead band where the previous choice (else clockwise) holds."""
    if abs(rho_m) < deadband_m:
        return previous if previous is not None else 1
    return 1 if rho_m > 0.0 else -1


def field(rel_x: float, rel_y: float, sigma: int, radius_m: float, lam: float) -> Point:
    """Eq. (17): the limit-cycle velocity (m/s) at a position relative to the centre."""
    v2 = rel_x * rel_x + rel_y * rel_y
    r2 = radius_m * radius_m
    eps = 1.0 / (r2 + v2)
    k = eps * (r2 - v2)
    return lam * (sigma * rel_y + k * rel_x), lam * (-sigma * rel_x + k * rel_y)


def _field_jacobian(rel_x: float, rel_y: float, sigma: int, radius_m: float, lam: float) -> tuple[float, ...]:
    """d(field)/d(position) of :func:`field` (row-major 2 x 2)."""
    v2 = rel_x * rel_x + rel_y * rel_y
    r2 = radius_m * radius_m
    s = r2 + v2
    k = (r2 - v2) / s
    # dk/dx = -2x/s - (r2-v2) 2x / s^2 = -4 r2 x / s^2
    dk = -4.0 * r2 / (s * s)
    kx, ky = dk * rel_x, dk * rel_y
    return (
        lam * (k + kx * rel_x),
        lam * (sigma + ky * rel_x),
        lam * (-sigma + kx * rel_y),
        lam * (k + ky * rel_y),
    )


def heading(
    here: Point, centre: Point, centre_velocity: Point, sigma: int, radius_m: float, v_max: float
) -> float:
    """Direction (rad) of the desired velocity ``f + u`` at ``here``, as :func:`control` uses."""
    fx, fy = field(here[0] - centre[0], here[1] - centre[1], sigma, radius_m, v_max / radius_m)
    return math.atan2(fy + centre_velocity[1], fx + centre_velocity[0])


def control(
    pose: Pose2,
    centre: Point,
    centre_velocity: Point,
    sigma: int,
    radius_m: float,
    v_max: float,
    w_max: float,
    k_heading: float = 2.0,
) -> tuple[float, float]:
    """Eq. (19): (v, w) that follows the cycle of ``radius_m`` around a centre moving at
    ``centre_velocity`` (m/s), within the limits ``v_max``/``w_max``."""
    rx, ry = pose.x_m - centre[0], pose.y_m - centre[1]
    lam = v_max / radius_m
    fx, fy = field(rx, ry, sigma, radius_m, lam)
    ux, uy = fx + centre_velocity[0], fy + centre_velocity[1]
    speed2 = ux * ux + uy * uy
    if speed2 < 1e-12:
        return 0.0, 0.0
    j = _field_jacobian(rx, ry, sigma, radius_m, lam)
    ax, ay = j[0] * fx + j[1] * fy, j[2] * fx + j[3] * fy
    curvature_rate = (ux * ay - uy * ax) / speed2
    err = wrap_angle(math.atan2(uy, ux) - pose.theta_rad)
    w = max(-w_max, min(w_max, curvature_rate + k_heading * err))
    v = min(v_max, math.sqrt(speed2)) * max(0.0, math.cos(err)) ** 2
    return v, w


def closest_approach(a: Point, va: Point, b: Point, vb: Point, horizon_s: float) -> tuple[float, float]:
    """(time in [0, horizon], distance) of the closest approach of two points moving straight."""
    px, py = b[0] - a[0], b[1] - a[1]
    ux, uy = vb[0] - va[0], vb[1] - va[1]
    uu = ux * ux + uy * uy
    t = 0.0 if uu < 1e-12 else max(0.0, min(horizon_s, -(px * ux + py * uy) / uu))
    return t, math.hypot(px + ux * t, py + uy * t)


def obstructs(
    me: Point,
    my_velocity: Point,
    other: Point,
    other_velocity: Point,
    radius_m: float,
    horizon_s: float = HORIZON_S,
) -> bool:
    """Whether ``other`` obstructs my way: it lies ahead of me (within 90 degrees of my
    direction of motion) and my motion brings me within ``radius_m`` of it within the horizon."""
    if my_velocity[0] ** 2 + my_velocity[1] ** 2 < 1e-6:
        return False
    ahead = (other[0] - me[0]) * my_velocity[0] + (other[1] - me[1]) * my_velocity[1] > 0.0
    if not ahead:
        return False
    _, d = closest_approach(me, my_velocity, other, other_velocity, horizon_s)
    return d < radius_m


@dataclass(frozen=True, slots=True)
class Mover:
    """What the role rule needs to know of a robot: where it is, how it moves, where it goes."""

    rid: RobotId
    position: Point
    velocity: Point
    destination: Point | None
    avoiding: RobotId | None = None


def must_avoid(me: Mover, other: Mover, radius_m: float) -> bool:
    """The dynamic role rule: does ``me`` switch to Collision Avoidance around ``other``?"""
    if other.avoiding == me.rid and me.avoiding != other.rid:
        return False  # it gives way to me: I keep my course as its dynamic obstacle
    mine = obstructs(me.position, me.velocity, other.position, other.velocity, radius_m)
    if not mine:
        return False
    theirs = obstructs(other.position, other.velocity, me.position, me.velocity, radius_m)
    return not theirs or yields(me, other)


def yields(me: Mover, other: Mover) -> bool:
    """When each robot obstructs the other (or both claim to avoid the other): ``me`` gives
    way if it alone is already avoiding, else if it is farther from its destination, else if
    its id is higher. Both robots evaluate this on the same shared states and agree."""
    mine, theirs = me.avoiding == other.rid, other.avoiding == me.rid
    if mine != theirs:
        return mine
    d_me = _to_destination(me)
    d_other = _to_destination(other)
    if abs(d_me - d_other) > TIE_M:
        return d_me > d_other
    return me.rid > other.rid


def _to_destination(m: Mover) -> float:
    if m.destination is None:
        return 0.0
    return math.dist(m.position, m.destination)


def passed(me: Point, destination: Point, centre: Point, radius_m: float) -> bool:
    """Exit test of an avoidance (ours, after Adouane 2009): the robot is on the destination's
    side of the line through the centre perpendicular to centre -> destination, and the straight
    way on keeps clear of the cycle."""
    cx, cy = centre
    side = (me[0] - cx) * (destination[0] - cx) + (me[1] - cy) * (destination[1] - cy)
    return side >= 0.0 and _segment_distance(centre, me, destination) >= radius_m


def _segment_distance(p: Point, a: Point, b: Point) -> float:
    dx, dy = b[0] - a[0], b[1] - a[1]
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0.0 else max(0.0, min(1.0, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / L2))
    return math.hypot(p[0] - (a[0] + t * dx), p[1] - (a[1] + t * dy))


def give_way_spot(
    nodes_x: NDArray[np.float64],
    nodes_y: NDArray[np.float64],
    me: Point,
    keeper: Mover,
    clearance_m: float,
    reach_m: float = 2.5,
) -> list[int]:
    """Where to wait when walls leave no room for a limit cycle (ours): candidate cells (indices
    into ``nodes_x``/``nodes_y``, nearest first) within ``reach_m`` of me that lie at least
    ``clearance_m`` from the keeper and from its way (the segment to its destination, up to
    4 m, and 3 s of its current motion), on my side of that way (never crossing in front of
    it)."""
    near = np.flatnonzero((np.abs(nodes_x - me[0]) < reach_m) & (np.abs(nodes_y - me[1]) < reach_m))
    x, y = nodes_x[near], nodes_y[near]
    kx, ky = keeper.position
    ok = np.hypot(x - kx, y - ky) >= clearance_m + 0.2
    ends = [(kx + 3.0 * keeper.velocity[0], ky + 3.0 * keeper.velocity[1])]
    if keeper.destination is not None:
        dx, dy = keeper.destination[0] - kx, keeper.destination[1] - ky
        scale = min(1.0, 4.0 / max(math.hypot(dx, dy), 1e-9))
        ends.append((kx + scale * dx, ky + scale * dy))
    for ex, ey in ends:
        sx, sy = ex - kx, ey - ky
        L2 = sx * sx + sy * sy
        t = np.clip(((x - kx) * sx + (y - ky) * sy) / L2, 0.0, 1.0) if L2 > 1e-12 else np.zeros_like(x)
        ok &= np.hypot(x - (kx + t * sx), y - (ky + t * sy)) >= clearance_m
        if L2 > 1e-12:
            mine = sx * (me[1] - ky) - sy * (me[0] - kx)
            if abs(mine) > 0.1 * math.sqrt(L2):
                ok &= (sx * (y - ky) - sy * (x - kx)) * mine > 0.0
    d = np.hypot(x - me[0], y - me[1])
    cand = near[ok]
    return [int(i) for i in cand[np.argsort(d[ok], kind="stable")]]
