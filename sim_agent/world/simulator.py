"""The simulated world: ground-truth map, robots, physics and sensor models (MobileSim-like).

* Kinematics: the unicycle of the paper's eq. (2), integrated exactly over each 100 ms step
  (MobileSim's cycle) after the commanded speeds pass the Pioneer's acceleration limits.
* Collisions: a robot whose next pose would overlap a wall (clearance below its radius) or
  another robot stays where it is with zero speed; each contact is counted once, until the
  two are 10 cm apart again.
* Odometry: the true motion increments with a multiplicative calibration error per robot
  (uniform within ±0.75 % by default, as MobileSim) and a little per-step noise, integrated
  in the robot's odometric frame.
* Laser: SICK LMS-like, ``laser_beams`` beams over ``laser_fov_rad``, ray cast on the grid and
  against the other robots' discs, Gaussian range noise.
* Camera: an evader detector with a field of view around the commanded pan, limited range and
  line-of-sight occlusion by walls and people; it reports bearing and range with noise.
* People (``sim.people``, :mod:`sim_agent.world.people`): walkers the laser sees as discs and
  the rendered camera draws; a robot is blocked by a person as by a robot, a person never
  pushes a robot, and robot-person contacts are counted apart from the robots' collisions.

All randomness comes from one seeded ``numpy.random.Generator``; the people have their own
(``default_rng([seed, 11])``), so a world without people draws exactly what it did before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import binary_dilation

from agent.config import GameConfig, RobotConfig, SimConfig
from agent.maps.grid import OccupancyGrid
from agent.maps.regions import clearance_m
from agent.types import (
    CameraFrame,
    Detection,
    DetectionSet,
    LaserScan,
    Odometry,
    Pose2,
    RobotId,
    Role,
    readonly,
    wrap_angle,
)
from sim_agent.world.camera_sensor import RenderedCameras
from sim_agent.world.people import Crowd, Person, RobotDisc

DT_S = 0.1
_RELEASE_M = 0.1  # a contact ends once the robots (or robot and wall) are this far apart again
_CANDIDATES = 8  # blocked coarse samples checked finely per beam before a full fine march


@dataclass(slots=True)
class SimRobot:
    """One robot's simulated state (mutable: the world is the effectful shell of the sim)."""

    rid: RobotId
    pose: Pose2
    radius_m: float
    v_mps: float = 0.0
    w_radps: float = 0.0
    cmd: tuple[float, float] = (0.0, 0.0)
    cmd_stamp_s: float = 0.0
    odom: Pose2 = field(default_factory=lambda: Pose2(0.0, 0.0, 0.0))
    stalled: bool = False
    touching: str = ""
    wall_collisions: int = 0
    robot_collisions: int = 0
    path_length_m: float = 0.0
    camera_pan_rad: float = 0.0
    active: bool = True
    odom_scale: tuple[float, float] = (1.0, 1.0)


class World:
    """Ground truth and physics for a game; ``step()`` advances 100 ms."""

    def __init__(
        self,
        grid: OccupancyGrid,
        robots: list[tuple[RobotId, Pose2]],
        sim: SimConfig,
        limits: RobotConfig,
        rng: np.random.Generator,
        marker_hues: tuple[int, ...] = GameConfig().marker_hues,
    ) -> None:
        self.grid = grid
        self.marker_hues = marker_hues  # evader k's marker hue (OpenCV 0-179; evader 0 the yellow)
        self.left: set[RobotId] = set()  # captured evaders: parked, their markers down (not seen)
        self.sim = sim
        self.limits = limits
        self.rng = rng
        self.time_s = 0.0
        self.steps = 0
        self._clear = clearance_m(grid, unknown_is_obstacle=False)
        self.clearance = self._clear
        self._occ = grid.occupied()
        self._pad = math.ceil(max(sim.laser_max_range_m, sim.camera_range_m) / grid.resolution_m) + 4
        dilated = binary_dilation(self._occ, structure=np.ones((5, 5), dtype=bool))
        self._occ_flat = np.pad(self._occ, self._pad, constant_values=True).ravel()
        self._dil_flat = np.pad(dilated, self._pad, constant_values=True).ravel()
        self._padded_w = self._occ.shape[1] + 2 * self._pad
        e = sim.odometry_error
        self.robots: dict[RobotId, SimRobot] = {
            rid: SimRobot(rid, pose, limits.radius_m, odom_scale=tuple(1.0 + rng.uniform(-e, e, 2)))
            for rid, pose in robots
        }
        for r in self.robots.values():
            if not self._pose_free(r, r.pose):
                raise ValueError(f"{r.rid} starts inside an obstacle at {r.pose}")
        self.min_pursuer_separation_m = self._pursuer_separation()
        self.robot_robot_collisions = 0
        self.contacts: list[tuple[float, RobotId, RobotId]] = []
        """(sim time s, robot, other) of every new robot-robot contact, for diagnosis."""
        self.scan_cache: dict[RobotId, LaserScan] = {}
        starts = [(r.pose.x_m, r.pose.y_m) for r in self.robots.values()]
        self.crowd = Crowd(sim.people, grid, self._clear, starts, sim.seed)
        self.cameras: RenderedCameras | None = None
        if sim.detector == "camera":
            self.cameras = RenderedCameras(self, sim.seed, sim.camera_period_s, sim.distractors)
        self._touching_pairs: set[tuple[RobotId, RobotId]] = set()

    # ------------------------------------------------------------ commands and physics

    def command(self, rid: RobotId, v_mps: float, w_radps: float) -> None:
        """Set a robot's velocity target; it holds until the firmware watchdog expires."""
        r = self.robots[rid]
        v, w = float(v_mps), float(w_radps)
        if not (math.isfinite(v) and math.isfinite(w)):  # the firmware takes no NaN: a stop
            v, w = 0.0, 0.0
        r.cmd = (v, w)
        r.cmd_stamp_s = self.time_s

    def deactivate(self, rid: RobotId) -> None:
        """Take a robot out of the game (its process died): it stops and stays put."""
        r = self.robots[rid]
        r.active, r.cmd = False, (0.0, 0.0)

    def leave(self, rid: RobotId) -> None:
        """A captured evader leaves the game: it stops where it is (a parked robot, still a body
        for lasers and collisions) and takes its marker down, so no camera detects it."""
        self.deactivate(rid)
        self.left.add(rid)

    def step(self) -> None:
        """Advance the world by one 100 ms cycle."""
        lim = self.limits
        for r in self.robots.values():
            v_cmd, w_cmd = r.cmd
            if self.time_s - r.cmd_stamp_s > self.sim.watchdog_s or not r.active:
                v_cmd, w_cmd = 0.0, 0.0
            v_cmd = max(-lim.max_v_mps, min(lim.max_v_mps, v_cmd))
            w_cmd = max(-lim.max_w_radps, min(lim.max_w_radps, w_cmd))
            r.v_mps = _ramp(r.v_mps, v_cmd, lim.accel_mps2, lim.decel_mps2, DT_S)
            w_acc = math.radians(300.0)
            r.w_radps = _ramp(r.w_radps, w_cmd, w_acc, w_acc, DT_S)
        moved: dict[RobotId, Pose2] = {
            rid: integrate_unicycle(r.pose, r.v_mps, r.w_radps, DT_S) for rid, r in self.robots.items()
        }
        for rid, r in self.robots.items():
            new = moved[rid]
            hit = ""
            other = rid
            if not self._pose_free(r, new):
                hit = "wall"
            else:
                for oid, o in self.robots.items():
                    if oid == rid:
                        continue
                    d_new = math.hypot(new.x_m - moved[oid].x_m, new.y_m - moved[oid].y_m)
                    d_old = math.hypot(new.x_m - o.pose.x_m, new.y_m - o.pose.y_m)
                    if min(d_new, d_old) < r.radius_m + o.radius_m:
                        hit, other = "robot", oid
                        break
            if not hit and self.crowd.people:
                person = self.crowd.overlapping(new.x_m, new.y_m, r.radius_m)
                if person >= 0:  # blocked as by a robot; counted apart (r.touching is for walls/robots)
                    hit = "person"
                    vx, vy = (new.x_m - r.pose.x_m) / DT_S, (new.y_m - r.pose.y_m) / DT_S
                    disc = RobotDisc(rid, r.pose.x_m, r.pose.y_m, r.radius_m, vx, vy)
                    self.crowd.touch(self.time_s, disc, person)
            if hit:
                if hit != "person" and r.touching != hit:
                    if hit == "wall":
                        r.wall_collisions += 1
                    else:
                        r.robot_collisions += 1
                        pair = (min(rid, other), max(rid, other))
                        if pair not in self._touching_pairs:
                            self._touching_pairs.add(pair)
                            self.robot_robot_collisions += 1
                            self.contacts.append((round(self.time_s, 2), rid, other))
                r.stalled = True
                if hit != "person":
                    r.touching = hit
                new = Pose2(r.pose.x_m, r.pose.y_m, wrap_angle(r.pose.theta_rad + r.w_radps * DT_S))
                if not self._pose_free(r, new):
                    new = r.pose
                r.v_mps = 0.0
            else:
                r.stalled = False
                if r.touching == "wall" and self._clearance_at(new) > r.radius_m + _RELEASE_M:
                    r.touching = ""
                if r.touching == "robot" and not any(rid in pair for pair in self._touching_pairs):
                    r.touching = ""
            self._integrate_odometry(r, new)
            r.path_length_m += r.pose.distance_to(new)
            r.pose = new
        self._touching_pairs = {
            (a, b)
            for a, b in self._touching_pairs
            if self.robots[a].pose.distance_to(self.robots[b].pose)
            < self.robots[a].radius_m + self.robots[b].radius_m + _RELEASE_M
        }
        if self.crowd.people:
            self.crowd.step(self.time_s, self._robot_discs(), DT_S)
        self.time_s = round(self.time_s + DT_S, 9)
        self.steps += 1
        self.min_pursuer_separation_m = min(self.min_pursuer_separation_m, self._pursuer_separation())

    @property
    def people(self) -> list[Person]:
        """Ground truth of the people now (positions, velocities, radii, ids), for benchmarks."""
        return self.crowd.people

    def _robot_discs(self) -> list[RobotDisc]:
        """Every robot as the people see it, with its velocity now (m/s)."""
        return [
            RobotDisc(
                rid, r.pose.x_m, r.pose.y_m, r.radius_m,
                r.v_mps * math.cos(r.pose.theta_rad), r.v_mps * math.sin(r.pose.theta_rad),
            )
            for rid, r in self.robots.items()
        ]

    def _clearance_at(self, pose: Pose2) -> float:
        row, col = self.grid.to_cell(pose.x_m, pose.y_m)
        h, w = self._clear.shape
        if not (0 <= row < h and 0 <= col < w):
            return 0.0
        return float(self._clear[row, col])

    def _pose_free(self, r: SimRobot, pose: Pose2) -> bool:
        return self._clearance_at(pose) >= r.radius_m

    def _integrate_odometry(self, r: SimRobot, new: Pose2) -> None:
        """Encoder odometry: the true increment scaled by the robot's own calibration error
        (translation and rotation factors drawn once in [1 - e, 1 + e], as MobileSim/Stage do)
        plus a little per-step noise (e / 4), integrated in the odometric frame."""
        old = r.pose
        dx, dy = new.x_m - old.x_m, new.y_m - old.y_m
        c, s = math.cos(old.theta_rad), math.sin(old.theta_rad)
        fwd, side = c * dx + s * dy, -s * dx + c * dy
        dth = wrap_angle(new.theta_rad - old.theta_rad)
        e = self.sim.odometry_error
        if e > 0.0 and (fwd != 0.0 or dth != 0.0):
            n_t, n_r = 0.25 * e * self.rng.standard_normal(2)
            fwd, side = fwd * (r.odom_scale[0] + n_t), side * (r.odom_scale[0] + n_t)
            dth = dth * (r.odom_scale[1] + n_r)
        r.odom = r.odom.compose(Pose2(fwd, side, dth))

    def _pursuer_separation(self) -> float:
        ps = [r.pose for r in self.robots.values() if r.rid.role is Role.PURSUER and r.active]
        best = math.inf
        for i in range(len(ps)):
            for j in range(i + 1, len(ps)):
                best = min(best, ps[i].distance_to(ps[j]))
        return best

    # ------------------------------------------------------------ sensors

    def odometry(self, rid: RobotId) -> Odometry:
        r = self.robots[rid]
        return Odometry(self.time_s, r.odom, r.v_mps, r.w_radps, r.stalled, 12.5, r.pose)

    def laser_due(self) -> bool:
        """True on the steps where a laser scan is produced (``laser_period_s``)."""
        every = max(1, round(self.sim.laser_period_s / DT_S))
        return self.steps % every == 0

    def camera_due(self) -> bool:
        every = max(1, round(self.sim.camera_period_s / DT_S))
        return self.steps % every == 0

    def scan(self, rid: RobotId) -> LaserScan:
        """A laser scan from robot ``rid`` (sensor at the robot's centre, facing forward)."""
        s = self.sim
        r = self.robots[rid]
        n = s.laser_beams
        a0 = -s.laser_fov_rad / 2.0
        inc = s.laser_fov_rad / (n - 1)
        angles: NDArray[np.float64] = r.pose.theta_rad + a0 + inc * np.arange(n, dtype=np.float64)
        ranges = self.cast(r.pose.x_m, r.pose.y_m, angles, s.laser_max_range_m, exclude=rid)
        hit = ranges < s.laser_max_range_m
        noisy = ranges + s.laser_noise_m * self.rng.standard_normal(n)
        noisy = np.where(hit, np.clip(noisy, 0.0, s.laser_max_range_m), s.laser_max_range_m)
        flags = np.where(hit, 0, 1).astype(np.uint8)
        flags.flags.writeable = False
        scan = LaserScan(self.time_s, a0, inc, readonly(noisy), s.laser_max_range_m, flags)
        self.scan_cache[rid] = scan
        return scan

    def cast(
        self,
        x: float,
        y: float,
        angles: NDArray[np.float64],
        max_range_m: float,
        exclude: RobotId | None = None,
    ) -> NDArray[np.float64]:
        """Ranges along ``angles`` from (x, y); ``max_range_m`` where nothing is hit.

        Walls: a coarse march at two cells per sample on the occupancy dilated by two cells
        (so no wall can be stepped over), then a fine march at a quarter cell on the true
        occupancy over the coarse steps that end in the first few dilated samples (a beam can
        run inside the dilated band of a wall it grazes), all beams at once. Several times fewer
        lookups than a fine march, the same answer to a few millimetres. Robots and people: discs.
        """
        res = self.grid.resolution_m
        c, s = np.cos(angles), np.sin(angles)
        n = len(angles)
        coarse = 2.0 * res
        steps = np.arange(coarse, max_range_m + coarse, coarse)
        blocked = self._lookup(self._dil_flat, x, y, c, s, np.broadcast_to(steps, (n, len(steps))))
        # a wall hit at t lies within one coarse step before the first blocked sample after t,
        # so checking the steps before the first few blocked samples, in order, finds it
        first = np.argsort(~blocked, axis=1, kind="stable")[:, :_CANDIDATES]
        valid = np.take_along_axis(blocked, first, axis=1)
        fine = 0.25 * res
        window = np.arange(-coarse + fine, fine / 2, fine)
        ts = (steps[first][:, :, None] + window[None, None, :]).reshape(n, -1)
        occ = self._lookup(self._occ_flat, x, y, c, s, np.maximum(ts, 0.0))
        occ &= np.repeat(valid, len(window), axis=1) & (ts > 0.0)
        j = occ.argmax(axis=1)
        has = occ[np.arange(n), j]
        ranges = np.where(has, ts[np.arange(n), j] - fine / 2, max_range_m)
        # beams that skimmed more dilated walls than we looked at: march them finely
        rest = ~has & valid[:, -1]
        if rest.any():
            fine_ts = np.arange(0.25 * res, max_range_m, 0.25 * res)
            far = self._first_hit(
                x, y, c[rest], s[rest], np.broadcast_to(fine_ts, (int(rest.sum()), len(fine_ts)))
            )
            ranges[rest] = np.where(np.isfinite(far), far, max_range_m)
        ranges = np.minimum(ranges, max_range_m)
        for oid, o in self.robots.items():
            if oid == exclude:
                continue
            dx, dy = o.pose.x_m - x, o.pose.y_m - y
            along = dx * c + dy * s
            perp2 = (dx * dx + dy * dy) - along * along
            r2 = o.radius_m * o.radius_m
            d = along - np.sqrt(np.maximum(r2 - perp2, 0.0))
            ranges = np.where((along > 0) & (perp2 < r2) & (d > 0) & (d < ranges), d, ranges)
        return self.crowd.ray_ranges(x, y, c, s, ranges)

    def _lookup(
        self,
        flat: NDArray[np.bool_],
        x: float,
        y: float,
        c: NDArray[np.float64],
        s: NDArray[np.float64],
        ts: NDArray[np.float64],
    ) -> NDArray[np.bool_]:
        """A padded, raveled grid at the points (x, y) + ts * (c, s).

        The grids carry a border of occupied cells wider than the laser's range, so every
        sample of a beam that starts on the map indexes inside them: no bounds checks."""
        res = self.grid.resolution_m
        col = ((x - self.grid.origin_x_m + ts * c[:, None]) / res).astype(np.intp)
        row = ((y - self.grid.origin_y_m + ts * s[:, None]) / res).astype(np.intp)
        return flat[(row + self._pad) * self._padded_w + (col + self._pad)]

    def _first_hit(
        self, x: float, y: float, c: NDArray[np.float64], s: NDArray[np.float64], ts: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Per beam, the first sample distance in ``ts`` (rows) on an occupied cell, else inf."""
        ts = np.maximum(ts, 0.0)
        occ = self._lookup(self._occ_flat, x, y, c, s, ts)
        first = occ.argmax(axis=1)
        hit = ts[np.arange(len(ts)), first] - 0.125 * self.grid.resolution_m
        return np.where(occ.any(axis=1), hit, np.inf)

    def line_of_sight(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """True when no occupied cell lies on the segment a-b."""
        d = math.dist(a, b)
        n = max(2, int(d / (0.5 * self.grid.resolution_m)) + 1)
        t = np.linspace(0.0, 1.0, n)
        row, col = self.grid.to_cell(a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t)
        ok = self.grid.inside(row, col)
        return bool(ok.all() and not self._occ[row, col].any())

    def set_camera_pan(self, rid: RobotId, pan_rad: float) -> None:
        self.robots[rid].camera_pan_rad = max(-math.pi, min(math.pi, float(pan_rad)))

    def camera(self, rid: RobotId) -> CameraFrame | DetectionSet | None:
        """What robot ``rid``'s camera gives this frame (None: no frame).

        ``detector = oracle``: the evader detections of a field-of-view, range and
        line-of-sight model (walls and people block it) with Gaussian bearing/range noise;
        ``camera``: a rendered image, for the agent's own marker detector.
        """
        s = self.sim
        r = self.robots[rid]
        if self.cameras is not None:
            return self.cameras.frame(rid, r.camera_pan_rad)
        found: list[Detection] = []
        for o in self.robots.values():
            if o.rid.role is not Role.EVADER or o.rid == rid or o.rid in self.left:
                continue
            dx, dy = o.pose.x_m - r.pose.x_m, o.pose.y_m - r.pose.y_m
            d = math.hypot(dx, dy)
            bearing = wrap_angle(math.atan2(dy, dx) - r.pose.theta_rad)
            if d > s.camera_range_m or abs(wrap_angle(bearing - r.camera_pan_rad)) > s.camera_fov_rad / 2:
                continue
            if not self.line_of_sight((r.pose.x_m, r.pose.y_m), (o.pose.x_m, o.pose.y_m)):
                continue
            if self.crowd.blocks_segment((r.pose.x_m, r.pose.y_m), (o.pose.x_m, o.pose.y_m)):
                continue
            nb, nr = self.rng.standard_normal(2)
            found.append(
                Detection(
                    wrap_angle(bearing + s.detection_bearing_sigma_rad * nb),
                    max(0.0, d + s.detection_range_sigma_m * nr),
                    1.0,
                    s.detection_bearing_sigma_rad,
                    s.detection_range_sigma_m,
                    o.rid.number,
                )
            )
        return DetectionSet(self.time_s, tuple(found), r.camera_pan_rad, s.camera_fov_rad, s.camera_range_m)

    # ------------------------------------------------------------ referee's view

    def evader_distance(self, pursuer: RobotId, evader: RobotId) -> float | None:
        """True distance (m) from ``pursuer`` to ``evader`` (None: no such robots)."""
        if pursuer not in self.robots or evader not in self.robots:
            return None
        return self.robots[evader].pose.distance_to(self.robots[pursuer].pose)

    def evader_distances(self) -> dict[RobotId, float]:
        """True distance from each active pursuer to the nearest evader still in the game (m)."""
        evaders = [
            r.pose for r in self.robots.values() if r.rid.role is Role.EVADER and r.rid not in self.left
        ]
        return {
            r.rid: min(e.distance_to(r.pose) for e in evaders)
            for r in self.robots.values()
            if r.rid.role is Role.PURSUER and evaders
        }


def _ramp(current: float, target: float, accel: float, decel: float, dt: float) -> float:
    """Move ``current`` toward ``target`` no faster than the accel/decel limits allow."""
    speeding_up = abs(target) > abs(current) and (target * current >= 0)
    limit = (accel if speeding_up else decel) * dt
    return current + max(-limit, min(limit, target - current))


def integrate_unicycle(pose: Pose2, v: float, w: float, dt: float) -> Pose2:
    """Exact integration of eq. (2) over ``dt`` at constant (v, w)."""
    th = pose.theta_rad
    if abs(w) < 1e-9:
        return Pose2(pose.x_m + v * dt * math.cos(th), pose.y_m + v * dt * math.sin(th), th)
    th2 = th + w * dt
    return Pose2(
        pose.x_m + v / w * (math.sin(th2) - math.sin(th)),
        pose.y_m - v / w * (math.cos(th2) - math.cos(th)),
        wrap_angle(th2),
    )
