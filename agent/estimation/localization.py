"""SLAM as the agent's pose source (``--localization slam``): pure, deterministic.

FastSLAM 2.0 with line landmarks (:mod:`agent.estimation.fastslam`) runs on every laser scan
with the odometry increment since the previous scan (odometry looked up at each scan's
timestamp, :func:`odometry_at`); between scans the pose is the last SLAM pose composed with
the odometry since. The control pose is the particles' weighted mean, and the log-odds
occupancy grid is built from the scans at those poses. The SLAM frame starts at the robot's
known start pose in the team frame, so poses and maps are in the team frame without merging
(the DESIGN's known-start-pose mode). Randomness comes from a generator seeded by (seed,
robot, scan count).

Other robots are not part of the building: a teammate driving ahead in a corridor would
otherwise be the only feature along it, and scan registration would lock onto it (the
follower "stands still"). :func:`mask_robots` flags the returns near every robot the agent
knows of before the scan reaches the filter and the map.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from agent.estimation.fastslam import init_slam, mean_pose, slam_update
from agent.estimation.occupancy import GridConfig, LogOddsGrid, empty_grid, integrate_scan
from agent.estimation.slam_types import SlamConfig, SlamState
from agent.types import BeamFlag, LaserScan, Odometry, Pose2


@dataclass(frozen=True, slots=True)
class SlamLocalizer:
    """The filter, the grid and where the last processed scan was taken.

    ``odom_at_scan`` is the odometric pose at the last processed scan (None before the first
    odometry), ``pose_at_scan`` the SLAM pose there (team frame); ``odom_log`` the last
    :data:`ODOM_LOG_LEN` odometry readings, to look up the odometry at a scan's timestamp.
    """

    slam: SlamState
    grid: LogOddsGrid
    grid_config: GridConfig
    odom_at_scan: Pose2 | None
    pose_at_scan: Pose2
    scans: int = 0
    odom_log: tuple[Odometry, ...] = ()


AGENT_SLAM = SlamConfig(n_particles=30, keep_trajectory=False)
"""The filter an agent runs: 30 particles (p99 update well inside the 200 ms scan period), no
per-step ancestry (a game's trajectory is not needed, and it would grow without bound)."""


def start_localizer(
    start: Pose2, config: SlamConfig = AGENT_SLAM, grid: GridConfig | None = None
) -> SlamLocalizer:
    """A localizer at the known start pose with an empty map whose cells lie on the team's
    lattice (origin on multiples of the resolution), so the team's maps merge cell for cell."""
    gcfg = grid or GridConfig()
    res = gcfg.resolution_m
    centre = Pose2(round(start.x_m / res) * res, round(start.y_m / res) * res, 0.0)
    return SlamLocalizer(init_slam(config, start), empty_grid(gcfg, centre), gcfg, None, start)


ROBOT_MASK_MARGIN_M = 0.5  # beyond the radius: both robots' pose errors, the shared poses' latency


def mask_robots(
    scan: LaserScan, pose: Pose2, robots: list[tuple[float, float]], radius_m: float
) -> LaserScan:
    """``scan`` with the returns within ``radius_m`` + :data:`ROBOT_MASK_MARGIN_M` of any of
    ``robots`` (team-frame positions; ``pose`` is the scanning robot's estimate) flagged
    :attr:`BeamFlag.ROBOT`, so SLAM neither registers on them nor maps them."""
    if not robots:
        return scan
    sensor = pose.compose(scan.mount)
    b = scan.bearings_rad + sensor.theta_rad
    x = sensor.x_m + scan.ranges_m * np.cos(b)
    y = sensor.y_m + scan.ranges_m * np.sin(b)
    r = np.asarray(robots, dtype=np.float64)
    d2 = (x[:, None] - r[None, :, 0]) ** 2 + (y[:, None] - r[None, :, 1]) ** 2
    near = (d2 < (radius_m + ROBOT_MASK_MARGIN_M) ** 2).any(axis=1)
    flags = np.zeros(len(scan.ranges_m), np.uint8) if scan.flags is None else np.array(scan.flags)
    robot = near & (flags == BeamFlag.OK)
    if not robot.any():
        return scan
    flags[robot] = BeamFlag.ROBOT
    flags.flags.writeable = False
    return replace(scan, flags=flags)


ODOM_LOG_LEN = 30  # 3 s of 100 ms odometry: longer than any scan's delivery delay


def odometry_at(log: tuple[Odometry, ...], stamp_s: float) -> Pose2:
    """The odometric pose at ``stamp_s``, interpolated between the readings around it (the
    oldest or newest reading outside the logged span). A scan reaches the agent a transfer
    time after it was taken (about 0.1 s at 38400 baud for a SICK LMS), and a robot turning at
    1 rad/s turns 6 degrees meanwhile: pairing a scan with the newest odometry would smear the
    map and corrupt registration. Scan and odometry stamps must come from one clock."""
    if stamp_s <= log[0].stamp_s:
        return log[0].pose
    for a, b in itertools.pairwise(log):
        if a.stamp_s <= stamp_s <= b.stamp_s:
            span = b.stamp_s - a.stamp_s
            f = (stamp_s - a.stamp_s) / span if span > 0.0 else 1.0
            d = a.pose.inverse().compose(b.pose)
            return a.pose.compose(Pose2(f * d.x_m, f * d.y_m, f * d.theta_rad))
    return log[-1].pose


def localize(
    loc: SlamLocalizer,
    odometry: tuple[Odometry, ...],
    scans: tuple[LaserScan, ...],
    seed: tuple[int, ...],
) -> tuple[SlamLocalizer, Pose2 | None]:
    """Fold this tick's odometry and scans; returns the new localizer and the pose (None
    until the first odometry). Only the newest scan of a tick is processed."""
    if not odometry and loc.odom_at_scan is None:
        return loc, None
    odom = odometry[-1].pose if odometry else None
    if odometry:
        loc = replace(loc, odom_log=(*loc.odom_log, *odometry)[-ODOM_LOG_LEN:])
    if loc.odom_at_scan is None:
        assert odom is not None
        loc = replace(loc, odom_at_scan=odom)
    if scans and odom is not None:
        at_scan = odometry_at(loc.odom_log, scans[-1].stamp_s)
        delta = loc.odom_at_scan.inverse().compose(at_scan)  # type: ignore[union-attr]
        rng = np.random.default_rng([*seed, loc.scans])
        slam = slam_update(loc.slam, delta, scans[-1], rng)
        pose = mean_pose(slam)
        grid = integrate_scan(loc.grid, scans[-1], pose, loc.grid_config)
        loc = SlamLocalizer(slam, grid, loc.grid_config, at_scan, pose, loc.scans + 1, loc.odom_log)
    if odom is None:
        return loc, loc.pose_at_scan
    assert loc.odom_at_scan is not None
    return loc, loc.pose_at_scan.compose(loc.odom_at_scan.inverse().compose(odom))
