"""The agent's SLAM localizer: odometry looked up at scan time, robots masked."""

from __future__ import annotations

import math

import numpy as np

from agent.config import Config, SimConfig
from agent.estimation.localization import localize, mask_robots, odometry_at, start_localizer
from agent.maps.loader import load_map
from agent.types import BeamFlag, LaserScan, Odometry, Pose2, RobotId, Role
from sim_agent.world.simulator import World

P1 = RobotId(Role.PURSUER, 1)


def odo(t: float, x: float, th: float) -> Odometry:
    return Odometry(t, Pose2(x, 0.0, th), 0.0, 0.0, False, 12.0, None)


def test_odometry_at_interpolates_between_readings_and_clamps_outside() -> None:
    log = (odo(1.0, 0.0, 0.0), odo(1.1, 0.1, 0.2), odo(1.2, 0.2, 0.4))
    mid = odometry_at(log, 1.15)
    assert math.isclose(mid.theta_rad, 0.3, abs_tol=1e-9)
    assert 0.14 < mid.x_m < 0.16
    assert odometry_at(log, 0.5) == log[0].pose and odometry_at(log, 9.0) == log[-1].pose


def _run(delay_ticks: int) -> float:
    """Drive a curve in the corridor; scans reach the localizer ``delay_ticks`` late with
    their true stamps. Returns the final position error (m)."""
    cfg = Config(sim=SimConfig(seed=0, pursuers=1))
    start = Pose2(1.5, 6.5, 0.0)
    world = World(load_map("corridor"), [(P1, start)], cfg.sim, cfg.robot, np.random.default_rng(0))
    loc = start_localizer(start)
    late: list[LaserScan] = []
    pose = start
    for k in range(150):
        world.command(P1, 0.4, 0.6 * math.sin(k / 15.0))
        world.step()
        if world.laser_due():
            late.append(world.scan(P1))
        due = tuple(late[:1]) if len(late) > delay_ticks // 2 else ()
        late = late[len(due):]
        loc, p = localize(loc, (world.odometry(P1),), due, (0, 1, 1))
        pose = p or pose
    t = world.robots[P1].pose
    return math.hypot(pose.x_m - t.x_m, pose.y_m - t.y_m)


def test_late_scans_localize_as_well_as_timely_ones() -> None:
    """Scans delivered 0.4 s late (a slow serial link) but stamped when taken: the localizer
    pairs each with the odometry of its stamp, so the error stays that of timely delivery."""
    on_time, late = _run(0), _run(4)
    assert on_time < 0.1
    assert late < on_time + 0.015  # pairing with the newest odometry instead: 0.038 m here


def test_robot_returns_are_flagged_and_others_kept() -> None:
    """Returns within radius + margin of a known robot become ROBOT; the rest stay OK."""
    ranges = np.array([2.0, 2.0, 2.0])
    scan = LaserScan(0.0, -0.5, 0.5, ranges, 8.0, np.zeros(3, np.uint8))
    here = Pose2(0.0, 0.0, 0.0)
    ahead = (2.0, 0.0)  # the middle beam hits it
    out = mask_robots(scan, here, [ahead], 0.25)
    assert out.flags is not None
    assert out.flags.tolist() == [BeamFlag.OK, BeamFlag.ROBOT, BeamFlag.OK]
    assert mask_robots(scan, here, [], 0.25) is scan
