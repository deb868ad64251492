"""People walking in the simulated world (``sim.people``, ``--people N``; issue 14).

Each person is a disc of 0.2-0.3 m radius that walks between random reachable points of the
building along shortest paths of a coarse planning grid (:mod:`agent.maps.planning`, sized for
the largest person), at its own speed in 0.3-1.2 m/s, and pauses 0-4 s at each goal. People
keep loosely clear of each other (they slow and sidestep when someone is right ahead, and
squeeze past one another when that gets them nowhere, as in a doorway); they notice robots
only on some legs of their walk, as people do. The hard rules hold every step: a person never
moves onto a cell closer to a wall than its radius, and a person whose step would overlap a
robot stops for that step (the world never pushes a robot). Robots are blocked by people as
by other robots (in :mod:`sim_agent.world.simulator`).

Contacts between a robot and a person are counted once per touch (until the two are
:data:`RELEASE_M` apart again), and blamed on the robot when its velocity had a positive
component toward the person at the contact.

All randomness comes from the crowd's own generator ``default_rng([seed, 11])``, so a world
without people draws exactly the same numbers as before people existed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.maps.grid import OccupancyGrid
from agent.maps.planning import PlanningGrid, build_planning_grid
from agent.types import RobotId

RADIUS_M = (0.2, 0.3)  # robot-sized to person-sized bodies
SPEED_MPS = (0.3, 1.2)  # a slow stroll to a brisk walk
PAUSE_S = (0.0, 4.0)  # standing at each goal (talking, reading a door sign)
HEIGHT_M = (1.5, 1.8)  # what the rendered camera draws
LEGS_M = 0.8  # trousers up to here, shirt above
START_AWAY_M = 1.5  # no person starts nearer than this to a robot's start
RELEASE_M = 0.1  # a robot-person contact ends once they are this far apart again
PLAN_RES_M = 0.2  # the people's planning grid (as the robots')
PLAN_MARGIN_M = 0.05  # paths keep this much more than the largest radius from walls
WAYPOINT_M = 0.15  # a waypoint this near counts as reached
AIM_M = 1.6  # walkers aim at the farthest waypoint this near that they can walk straight to
AIM_WAYPOINTS = 8  # ... among the next this many
_T = np.linspace(0.0, 1.0, 12)[None, :]  # samples along a straight walk (0.15 m apart at most)
LOOK_AHEAD_M = 1.0  # someone this far ahead, in the walker's lane, makes them slow and sidestep
LANE_M = 0.2  # extra half-width of the lane beyond the two radii
SLOW = 0.5  # speed factor while yielding
SIDESTEP_RAD = 0.6  # heading offset while yielding (to the side away from the other)
TRIES_RAD = (0.0, -0.5, 0.5, -1.0, 1.0, -1.6, 1.6)  # headings tried when the wanted step is blocked
AVOID_NEAR_M = 2.0  # a new leg goes round robots, and round people this near
NOTICE_P = 0.6  # share of walking legs on which a person yields to robots at all
SQUEEZE_S = 1.0  # no headway this long among people: squeeze past them (as in a doorway)
GIVE_UP_S = 4.0  # no headway this long: pick another goal
MARKER_LIKE_P = 0.2  # share of people in a marker-coloured shirt (the tracker's hard case)

# BGR. Ordinary clothes, and shirts near the evader marker's hue (0, 215, 245): saturated
# yellows inside the marker detector's HSV band, on a whole torso rather than its small panel.
SHIRTS = (
    (40, 40, 40), (200, 200, 200), (120, 60, 20), (40, 40, 170), (60, 120, 40),
    (140, 110, 90), (90, 60, 120), (30, 90, 160), (170, 140, 60), (80, 80, 80),
)
MARKER_LIKE_SHIRTS = ((0, 210, 240), (20, 200, 230), (10, 190, 250))
TROUSERS = ((50, 35, 25), (30, 30, 30), (110, 80, 50), (70, 70, 75), (60, 90, 110))


@dataclass(slots=True)
class Person:
    """One walker's ground truth (m, m/s) and walking state.

    Mutable on purpose: the crowd is part of the world's effectful shell, stepped in place
    every 100 ms like :class:`~sim_agent.world.simulator.SimRobot`. ``vx_mps``/``vy_mps`` are
    the displacement of the last step over its duration.
    """

    pid: int
    x_m: float
    y_m: float
    radius_m: float
    height_m: float
    speed_mps: float
    shirt_bgr: tuple[int, int, int]
    trousers_bgr: tuple[int, int, int]
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    path: list[tuple[float, float]] = field(default_factory=list)
    pause_s: float = 0.0
    attentive: bool = False
    blocked_s: float = 0.0
    """How long the person has made no headway toward the next waypoint (s)."""


@dataclass(frozen=True, slots=True)
class RobotDisc:
    """A robot as people see it: centre, radius and velocity (m, m/s)."""

    rid: RobotId
    x_m: float
    y_m: float
    radius_m: float
    vx_mps: float
    vy_mps: float


class Crowd:
    """Every person of a world, their walking, and their contacts with robots."""

    def __init__(
        self,
        n: int,
        grid: OccupancyGrid,
        clearance: NDArray[np.float32],
        robot_starts: list[tuple[float, float]],
        seed: int,
    ) -> None:
        self.grid = grid
        self._clear = clearance
        self.rng = np.random.default_rng([seed, 11])
        self.people: list[Person] = []
        self.touching: set[tuple[RobotId, int]] = set()
        self.contacts_all = 0
        self.blamed: list[tuple[float, RobotId, int]] = []
        """(sim time s, robot, person id) of every contact the robot is to blame for."""
        self.planner: PlanningGrid | None = None
        self._goals: NDArray[np.intp] = np.empty(0, dtype=np.intp)
        if n <= 0:
            return
        self.planner = build_planning_grid(
            grid, RADIUS_M[1], PLAN_MARGIN_M, PLAN_RES_M, seeds=robot_starts or None
        )
        pg = self.planner
        rows, cols = np.unravel_index(pg.cell_of_node, pg.shape)
        gx, gy = pg.node_xy(np.arange(pg.n_nodes))
        frow, fcol = grid.to_cell(gx, gy)
        h, w = clearance.shape
        inside = (frow >= 0) & (frow < h) & (fcol >= 0) & (fcol < w)
        fine = np.where(inside, clearance[np.clip(frow, 0, h - 1), np.clip(fcol, 0, w - 1)], 0.0)
        ok = pg.traversable[rows, cols] & (fine >= RADIUS_M[1] + PLAN_MARGIN_M)
        self._goals = np.flatnonzero(ok)
        if len(self._goals) == 0:
            raise ValueError("no free space for people on this map")
        starts = np.asarray(robot_starts, dtype=np.float64).reshape(-1, 2)
        far = np.ones(len(gx), dtype=bool)
        for sx, sy in starts:
            far &= np.hypot(gx - sx, gy - sy) >= START_AWAY_M
        candidates = self._goals[far[self._goals]]
        order = self.rng.permutation(candidates)
        k = 0
        for pid in range(n):
            radius = float(self.rng.uniform(*RADIUS_M))
            marker_like = self.rng.random() < MARKER_LIKE_P
            palette = MARKER_LIKE_SHIRTS if marker_like else SHIRTS
            shirt = palette[int(self.rng.integers(len(palette)))]
            trousers = TROUSERS[int(self.rng.integers(len(TROUSERS)))]
            while k < len(order):
                x, y = float(gx[order[k]]), float(gy[order[k]])
                k += 1
                if all(math.hypot(x - q.x_m, y - q.y_m) >= radius + q.radius_m + 0.3 for q in self.people):
                    break
            else:
                raise ValueError(f"no room for {n} people on this map ({pid} placed)")
            self.people.append(
                Person(
                    pid, x, y, radius, float(self.rng.uniform(*HEIGHT_M)),
                    float(self.rng.uniform(*SPEED_MPS)), shirt, trousers,
                    pause_s=float(self.rng.uniform(*PAUSE_S)),
                )
            )

    # ------------------------------------------------------------ geometry

    def clearance_at(self, x: float, y: float) -> float:
        """The world's clearance (m) at a point, as the robots' collision test reads it."""
        g = self.grid
        row = math.floor((y - g.origin_y_m) / g.resolution_m)
        col = math.floor((x - g.origin_x_m) / g.resolution_m)
        h, w = self._clear.shape
        if not (0 <= row < h and 0 <= col < w):
            return 0.0
        return float(self._clear[row, col])

    def overlapping(self, x: float, y: float, radius_m: float, skip: int = -1) -> int:
        """Index of the first person a disc at (x, y) would overlap (-1: none)."""
        for i, q in enumerate(self.people):
            if i != skip and math.hypot(x - q.x_m, y - q.y_m) < radius_m + q.radius_m:
                return i
        return -1

    def discs(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Centres and radii (m) of every person, as arrays."""
        a = np.array([(q.x_m, q.y_m, q.radius_m) for q in self.people], dtype=np.float64).reshape(-1, 3)
        return a[:, 0], a[:, 1], a[:, 2]

    def ray_ranges(
        self, x: float, y: float, c: NDArray[np.float64], s: NDArray[np.float64], ranges: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``ranges`` shortened where a ray from (x, y) along (c, s) meets a person first."""
        if not self.people:
            return ranges
        px, py, pr = self.discs()
        dx, dy = px - x, py - y  # (people,)
        along = c[:, None] * dx[None, :] + s[:, None] * dy[None, :]  # (beams, people)
        perp2 = (dx * dx + dy * dy)[None, :] - along * along
        r2 = (pr * pr)[None, :]
        d = along - np.sqrt(np.maximum(r2 - perp2, 0.0))
        d = np.where((along > 0) & (perp2 < r2) & (d > 0), d, np.inf)
        return np.minimum(ranges, d.min(axis=1))

    def blocks_segment(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """True when some person's disc crosses the segment a-b (a line of sight)."""
        ax, ay = a
        ex, ey = b[0] - ax, b[1] - ay
        n2 = ex * ex + ey * ey
        for q in self.people:
            t = 0.0 if n2 == 0.0 else max(0.0, min(1.0, ((q.x_m - ax) * ex + (q.y_m - ay) * ey) / n2))
            if math.hypot(ax + t * ex - q.x_m, ay + t * ey - q.y_m) < q.radius_m:
                return True
        return False

    # ------------------------------------------------------------ contacts

    def touch(self, t_s: float, robot: RobotDisc, i: int) -> None:
        """A robot and person ``i`` met (one would have overlapped the other): count it once
        per touch, and blame the robot when it was moving toward the person."""
        q = self.people[i]
        key = (robot.rid, q.pid)
        if key in self.touching:
            return
        self.touching.add(key)
        self.contacts_all += 1
        if robot.vx_mps * (q.x_m - robot.x_m) + robot.vy_mps * (q.y_m - robot.y_m) > 1e-9:
            self.blamed.append((round(t_s, 2), robot.rid, q.pid))

    def release(self, robots: list[RobotDisc]) -> None:
        """Forget the touches of pairs that are :data:`RELEASE_M` apart again."""
        if not self.touching:
            return
        at = {r.rid: r for r in robots}
        by_pid = {q.pid: q for q in self.people}
        keep = set()
        for rid, pid in self.touching:
            r, q = at[rid], by_pid[pid]
            if math.hypot(r.x_m - q.x_m, r.y_m - q.y_m) < r.radius_m + q.radius_m + RELEASE_M:
                keep.add((rid, pid))
        self.touching = keep

    # ------------------------------------------------------------ walking

    def step(self, t_s: float, robots: list[RobotDisc], dt_s: float) -> None:
        """Advance every person by ``dt_s`` (after the robots moved), then release touches."""
        for i, q in enumerate(self.people):
            x0, y0 = q.x_m, q.y_m
            self._walk(t_s, i, q, robots, dt_s)
            q.vx_mps, q.vy_mps = (q.x_m - x0) / dt_s, (q.y_m - y0) / dt_s
        self.release(robots)

    def _new_leg(self, q: Person, robots: list[RobotDisc]) -> None:
        """Choose the next goal and a path to it, round where the robots and the people nearby
        stand now (people see a robot standing in a corridor; they do not foresee where it
        drives)."""
        assert self.planner is not None
        q.attentive = bool(self.rng.random() < NOTICE_P)
        q.blocked_s = 0.0
        near = [
            (o.x_m, o.y_m, o.radius_m) for o in self.people
            if o is not q and math.hypot(o.x_m - q.x_m, o.y_m - q.y_m) < AVOID_NEAR_M
        ]
        near += [(r.x_m, r.y_m, r.radius_m) for r in robots]
        avoid = tuple((x, y, rad + q.radius_m + LANE_M) for x, y, rad in near)
        for _ in range(5):
            goal = int(self.rng.choice(self._goals))
            gx, gy = self.planner.node_xy(goal)
            path = self.planner.plan((q.x_m, q.y_m), (float(gx), float(gy)), avoid)
            if path:
                q.path = [(float(x), float(y)) for x, y in path]
                return
        q.pause_s = float(self.rng.uniform(*PAUSE_S))  # nowhere to go from here: wait, retry

    def _aim(self, q: Person) -> tuple[float, float]:
        """The waypoint to walk toward: the farthest of the next few within :data:`AIM_M` with a
        straight walk to it clear of walls (by the person's radius plus the path margin); the
        ones before it count as passed. Cuts the grid path's corners, and a walker stepping
        aside for someone still heads on down the corridor, not back to a point behind."""
        pts = np.asarray(q.path[:AIM_WAYPOINTS], dtype=np.float64)
        far = np.flatnonzero(np.hypot(pts[:, 0] - q.x_m, pts[:, 1] - q.y_m) <= AIM_M)
        if len(far) <= 1:
            return q.path[0]
        cand = pts[1 : far[-1] + 1]
        # both ends lie on the grid (the person, planner cells), so every sample between does
        g = self.grid
        col = ((q.x_m + (cand[:, 0:1] - q.x_m) * _T) - g.origin_x_m) // g.resolution_m
        row = ((q.y_m + (cand[:, 1:2] - q.y_m) * _T) - g.origin_y_m) // g.resolution_m
        clear = self._clear[row.astype(np.intp), col.astype(np.intp)]
        good = np.flatnonzero((clear >= q.radius_m + PLAN_MARGIN_M).all(axis=1))
        if len(good) == 0:
            return q.path[0]
        k = int(good[-1]) + 1
        del q.path[:k]
        return q.path[0]

    def _walk(self, t_s: float, i: int, q: Person, robots: list[RobotDisc], dt_s: float) -> None:
        if q.pause_s > 0.0:
            q.pause_s = max(0.0, q.pause_s - dt_s)
            return
        while q.path and math.hypot(q.path[0][0] - q.x_m, q.path[0][1] - q.y_m) < WAYPOINT_M:
            q.path.pop(0)
            if not q.path:  # arrived: stand a while, then the next leg
                q.pause_s = float(self.rng.uniform(*PAUSE_S))
                return
        if not q.path:
            self._new_leg(q, robots)
            return
        tx, ty = self._aim(q)
        heading = math.atan2(ty - q.y_m, tx - q.x_m)
        speed = q.speed_mps
        # yield to someone right ahead: other people always, robots when the person notices them
        c, s = math.cos(heading), math.sin(heading)
        ahead = [(o.x_m, o.y_m, o.radius_m) for j, o in enumerate(self.people) if j != i]
        if q.attentive:
            ahead += [(r.x_m, r.y_m, r.radius_m) for r in robots]
        for ox, oy, orad in ahead:
            dx, dy = ox - q.x_m, oy - q.y_m
            along, side = c * dx + s * dy, -s * dx + c * dy
            if 0.0 < along < LOOK_AHEAD_M + orad and abs(side) < q.radius_m + orad + LANE_M:
                speed *= SLOW
                heading += -SIDESTEP_RAD if side >= 0.0 else SIDESTEP_RAD
                break
        to_go = math.hypot(tx - q.x_m, ty - q.y_m)
        step = min(speed * dt_s, to_go + WAYPOINT_M)
        squeeze = q.blocked_s >= SQUEEZE_S
        for dh in TRIES_RAD:
            nx = q.x_m + step * math.cos(heading + dh)
            ny = q.y_m + step * math.sin(heading + dh)
            if self.clearance_at(nx, ny) < q.radius_m:
                continue
            if not squeeze and self.overlapping(nx, ny, q.radius_m, skip=i) >= 0:
                continue
            hit = next(
                (r for r in robots if math.hypot(nx - r.x_m, ny - r.y_m) < q.radius_m + r.radius_m), None
            )
            if hit is not None:
                # the world must not push a robot: a person who did not notice it bumps into it
                # and stops for this step; one who did steps round it if there is room
                self.touch(t_s, hit, i)
                if not q.attentive:
                    break
                continue
            q.x_m, q.y_m = nx, ny
            headway = to_go - math.hypot(tx - nx, ty - ny)
            q.blocked_s = 0.0 if headway > 0.25 * step else q.blocked_s + dt_s
            return
        q.blocked_s += dt_s
        if q.blocked_s >= GIVE_UP_S:  # stuck: stand a while, then a new leg round what is in the way
            q.path = []
            q.pause_s = float(self.rng.uniform(*PAUSE_S))
