"""Laser moving-object measurements (tracking.moving): bodies not in the map found at their
centres, the map's walls and the masked teammates ignored, and the marker measurement."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from agent.estimation.occupancy import GridConfig, build_grid
from agent.estimation.tracking.moving import (
    MovingConfig,
    marker_measurement,
    moving_objects,
    static_from_grid,
    static_from_logodds,
    static_from_occupied,
)
from agent.estimation.tracking.tracks import MeasurementKind
from agent.maps.grid import OCCUPIED, OccupancyGrid, rasterize_segments
from agent.types import BeamFlag, Detection, LaserScan, Pose2
from tests.worlds import ROOM, raycast_discs


def scan_world(walls: NDArray[np.float64], discs: list[tuple[float, float, float]],
               pose: tuple[float, float, float], *, sigma: float = 0.0, seed: int = 0,
               beams: int = 361, stamp_s: float = 0.0) -> LaserScan:
    """A 180° scan of wall segments and discs (x, y, radius) from ``pose``."""
    scan, r = raycast_discs(walls, discs, pose, beams=beams)
    hit = np.isfinite(r)
    if sigma > 0.0:
        r = np.where(hit, r + sigma * np.random.default_rng(seed).standard_normal(len(r)), r)
    flags = np.where(hit, BeamFlag.OK, BeamFlag.NO_RETURN).astype(np.uint8)
    return LaserScan(stamp_s, scan.angle_min_rad, scan.angle_increment_rad,
                     np.where(hit, r, 30.0), 30.0, flags)


def wall_map(walls: NDArray[np.float64], res: float = 0.05) -> OccupancyGrid:
    occ = np.zeros((round(8 / res), round(10 / res)), dtype=bool)
    rasterize_segments(occ, walls, -4.0, -3.0, res)
    return OccupancyGrid(np.where(occ, OCCUPIED, 0).astype(np.int8), res, -4.0, -3.0)


POSE = (0.0, 0.0, 0.0)


def test_finds_a_disc_not_in_the_map_at_its_centre() -> None:
    grid = wall_map(ROOM)
    for radius in (0.2, 0.3):
        scan = scan_world(ROOM, [(3.0, -1.0, radius)], POSE, sigma=0.01)
        found = moving_objects(scan, Pose2(*POSE), static_from_grid(grid))
        assert len(found) == 1
        m = found[0]
        assert math.dist(m.position, (3.0, -1.0)) < 0.06
        assert m.kind is MeasurementKind.LASER
        a, b, c, d = m.covariance
        assert b == c and a > 0 and d > 0 and a * d - b * c > 0
        assert math.sqrt(max(a, d)) < 0.15


def test_the_maps_walls_give_nothing_and_an_unmapped_wall_is_too_wide() -> None:
    grid = wall_map(ROOM)
    scan = scan_world(ROOM, [], POSE, sigma=0.01)
    assert moving_objects(scan, Pose2(*POSE), static_from_grid(grid)) == []
    # without the map every wall is unexplained, and all of them are far wider than a body
    # (the slanted board is 1.1 m long)
    assert moving_objects(scan, Pose2(*POSE), None) == []


def test_masked_teammates_and_tiny_clusters_are_dropped() -> None:
    grid = wall_map(ROOM)
    scan = scan_world(ROOM, [(2.0, 1.5, 0.25), (3.0, -1.0, 0.25)], POSE)
    pose = Pose2(*POSE)
    both = moving_objects(scan, pose, static_from_grid(grid))
    assert len(both) == 2
    one = moving_objects(scan, pose, static_from_grid(grid), teammates=[(2.0, 1.5)])
    assert len(one) == 1 and math.dist(one[0].position, (3.0, -1.0)) < 0.06
    # a thin pole far away yields one or two returns: no measurement
    pole = scan_world(ROOM, [(4.5, 0.0, 0.02)], POSE)
    assert moving_objects(pole, pose, static_from_grid(grid)) == []
    strict = MovingConfig(min_points=100)
    assert moving_objects(scan, pose, static_from_grid(grid), cfg=strict) == []


def test_a_robot_pose_and_mount_put_the_measurement_in_the_team_frame() -> None:
    grid = wall_map(ROOM)
    pose = Pose2(-1.0, 0.5, 0.3)
    mount = Pose2(0.1, 0.0, 0.0)
    sensor = pose.compose(mount)
    scan = scan_world(ROOM, [(2.5, 2.0, 0.25)], (sensor.x_m, sensor.y_m, sensor.theta_rad))
    scan = LaserScan(scan.stamp_s, scan.angle_min_rad, scan.angle_increment_rad, scan.ranges_m,
                     scan.max_range_m, scan.flags, mount)
    found = moving_objects(scan, pose, static_from_grid(grid))
    assert len(found) == 1 and math.dist(found[0].position, (2.5, 2.0)) < 0.06


def test_the_map_being_built_explains_the_walls_it_has_seen() -> None:
    scans = [scan_world(ROOM, [], POSE, sigma=0.01, seed=k) for k in range(3)]
    grid = build_grid(scans, [Pose2(*POSE)] * 3, GridConfig())
    body = scan_world(ROOM, [(3.0, -1.0, 0.25)], POSE, sigma=0.01, seed=7)
    found = moving_objects(body, Pose2(*POSE), static_from_logodds(grid))
    assert len(found) == 1 and math.dist(found[0].position, (3.0, -1.0)) < 0.06
    # one scan's hits are not structure yet: a body seen once is still a moving object
    once = build_grid([body], [Pose2(*POSE)], GridConfig())
    assert len(moving_objects(body, Pose2(*POSE), static_from_logodds(once))) == 1
    occ = once.logodds >= 0.5  # the trinary map's threshold would absorb it at once
    assert moving_objects(body, Pose2(*POSE), static_from_occupied(occ, once.origin_x_m, once.origin_y_m,
                                                                    once.resolution_m)) == []


def test_marker_measurement_turns_polar_into_cartesian() -> None:
    pose = Pose2(1.0, 2.0, math.pi / 2)
    det = Detection(bearing_rad=0.0, range_m=3.0, confidence=0.8, sigma_bearing_rad=0.02,
                    sigma_range_m=0.05)
    m = marker_measurement(det, pose, 4.0)
    assert m is not None and m.kind is MeasurementKind.MARKER and m.confidence == 0.8
    assert m.position == pytest.approx((1.0, 5.0), abs=1e-12)
    a, b, c, d = m.covariance
    assert b == c
    assert a == pytest.approx((3.0 * 0.02) ** 2)  # across the bearing: x
    assert d == pytest.approx(0.05**2)  # along the bearing: y
    assert b == pytest.approx(0.0, abs=1e-12) and m.stamp_s == 4.0
    assert marker_measurement(Detection(0.1, None), pose, 4.0) is None
