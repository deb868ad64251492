"""Laser ray casting against a known map and the evader detector's field of view."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.config import RobotConfig, SimConfig
from agent.maps.grid import OCCUPIED
from agent.types import Pose2, RobotId, Role
from sim_agent.world.simulator import World
from tests.worlds import box_room

P1, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.EVADER, 0)


def test_laser_ranges_match_the_room_geometry() -> None:
    """In a 10 m x 6 m room, beams hit the walls at the analytic distances (±1.5 cm + noise)."""
    grid = box_room()
    w = World(
        grid,
        [(P1, Pose2(5.0, 3.0, 0.0))],
        SimConfig(laser_noise_m=0.0, detector="oracle"),
        RobotConfig(),
        np.random.default_rng(0),
    )
    s = w.scan(P1)
    assert len(s.ranges_m) == 181
    assert s.angle_min_rad == pytest.approx(-math.pi / 2)
    assert s.angle_increment_rad == pytest.approx(math.radians(1.0))
    b = s.bearings_rad
    # inner faces of the border walls: x = 9.95 ahead, y = 0.05 and 5.95 at the sides
    expect = np.minimum(
        np.where(np.cos(b) > 1e-9, (9.95 - 5.0) / np.maximum(np.cos(b), 1e-9), np.inf),
        np.where(np.abs(np.sin(b)) > 1e-9, (2.95) / np.maximum(np.abs(np.sin(b)), 1e-9), np.inf),
    )
    expect = np.minimum(expect, 8.0)
    ok = np.abs(s.ranges_m - expect) < 0.015
    assert ok.mean() > 0.97, np.abs(s.ranges_m - expect).max()


def test_laser_noise_is_about_five_millimetres() -> None:
    """Range noise has the configured spread (SICK LMS: ±5 mm)."""
    grid = box_room()
    w = World(grid, [(P1, Pose2(5.0, 3.0, 0.0))], SimConfig(), RobotConfig(), np.random.default_rng(4))
    clean = World(
        grid,
        [(P1, Pose2(5.0, 3.0, 0.0))],
        SimConfig(laser_noise_m=0.0, detector="oracle"),
        RobotConfig(),
        np.random.default_rng(4),
    )
    d = np.concatenate([w.scan(P1).ranges_m - clean.scan(P1).ranges_m for _ in range(20)])
    assert 0.004 < d.std() < 0.006


def test_robots_are_visible_to_each_others_laser() -> None:
    """A robot 2 m ahead returns a range of 2 m minus its radius on the centre beam."""
    w = World(
        box_room(),
        [(P1, Pose2(3.0, 3.0, 0.0)), (E0, Pose2(5.0, 3.0, 0.0))],
        SimConfig(laser_noise_m=0.0, detector="oracle"),
        RobotConfig(),
        np.random.default_rng(0),
    )
    s = w.scan(P1)
    assert s.ranges_m[90] == pytest.approx(2.0 - 0.26, abs=0.01)
    assert s.flags is not None and s.flags[90] == 0


def test_no_return_beams_are_flagged_at_max_range() -> None:
    """Beyond the laser's range a beam reads max range with the no-return flag."""
    grid = box_room(30.0, 6.0)
    w = World(
        grid,
        [(P1, Pose2(2.0, 3.0, 0.0))],
        SimConfig(laser_noise_m=0.0, detector="oracle"),
        RobotConfig(),
        np.random.default_rng(0),
    )
    s = w.scan(P1)
    assert s.ranges_m[90] == 8.0 and s.flags is not None and s.flags[90] == 1


def detector_world(evader: Pose2, wall: bool = False) -> World:
    grid = box_room()
    if wall:
        data = grid.data.copy()
        data[:, 100] = OCCUPIED  # a wall at x = 5 m
        grid = type(grid)(data, grid.resolution_m, 0.0, 0.0)
    return World(
        grid, [(P1, Pose2(2.0, 3.0, 0.0)), (E0, evader)], SimConfig(detector="oracle"), RobotConfig(),
        np.random.default_rng(0),
    )


def test_detector_reports_bearing_and_range_in_view() -> None:
    """An evader 4 m ahead is detected with bearing ~0 and range ~4 m."""
    w = detector_world(Pose2(6.0, 3.0, 0.0))
    ds = w.camera(P1)
    assert len(ds.detections) == 1
    d = ds.detections[0]
    assert d.bearing_rad == pytest.approx(0.0, abs=math.radians(4))
    assert d.range_m == pytest.approx(4.0, abs=0.2)


def test_detector_respects_field_of_view_pan_and_range() -> None:
    """Outside the camera's 60° view nothing is seen, until the camera pans to it."""
    w = detector_world(Pose2(2.0, 5.0, 0.0))  # 90° to the left
    assert w.camera(P1).detections == ()
    w.set_camera_pan(P1, math.radians(90))
    assert len(w.camera(P1).detections) == 1
    far = detector_world(Pose2(9.5, 3.0, 0.0))
    far.sim = SimConfig(camera_range_m=5.0, detector="oracle")
    assert far.camera(P1).detections == ()


def test_detector_is_occluded_by_walls() -> None:
    """A wall between pursuer and evader hides it."""
    assert detector_world(Pose2(7.0, 3.0, 0.0), wall=True).camera(P1).detections == ()
