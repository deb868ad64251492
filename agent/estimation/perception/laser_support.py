"""What the robot's own laser scan says about a marker candidate: its range and whether a robot
carries it.

Laser support is the physical check that tells the marker from things of its colour: the
marker is carried by a robot, so the laser plane must cut a free-standing, robot-sized body at
the marker's bearing (a short cluster of returns about the robot's diameter wide, standing in
front of what lies behind it), where a poster of the same colour hangs on a wall, whose returns
run on continuously (:func:`laser_support`; :func:`robot_bulge` for a robot touching a wall). A
laser return much nearer than the marker's apparent size implies is an occluder (a teammate in
front, the marker showing above its body): the robot is looked for past the occluder
(:func:`body_behind_occluder`), else the size-implied range is reported with a larger σ
(:func:`range_evidence`). Beams are seen from the camera (:class:`ScanPoints`), so the parallax
between the two sensors is handled. Distances in m, angles in rad (robot axes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.estimation.perception.markers import MarkerConfig, gauss
from agent.types import BeamFlag, LaserScan, Pose2, wrap_angle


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
                score = gauss(max(short, 0.0), cfg.size_range_sigma * size_range_m)
                return RangeEvidence(None, sigma0, score, 1.0, "empty")
        return RangeEvidence(None, sigma0, 1.0, 1.0, "none")
    laser = surface + cfg.body_radius_m
    e = math.log(size_range_m / laser)
    sup = laser_support(points, bearing_rad, cfg, 2.0 * window_rad)
    if e <= cfg.occluder_margin:
        support = sup.score if sup is not None else 1.0
        return RangeEvidence(laser, sigma0 + 0.01 * laser, gauss(e, cfg.size_tolerance), support,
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

