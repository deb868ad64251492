"""Marker detection on rendered images: bearing, range, occlusion, distractors, laser support
(posters on walls, evaders near walls or behind teammates), timing; camera detection in a whole
lock-step game; the camera benchmark's scoring and game mode."""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import asdict, replace

import numpy as np
import pytest

from agent.config import load_config
from agent.core.perceive import MarkerPerception
from agent.estimation.perception.detector import MarkerDetector, detection_to_map
from agent.estimation.perception.laser_support import (
    SIDE_NEARER,
    LaserSupport,
    ScanPoints,
    laser_support,
    range_from_scan,
    robot_bulge,
)
from agent.estimation.perception.markers import MarkerConfig
from agent.maps.grid import OCCUPIED, OccupancyGrid
from agent.maps.loader import load_map
from agent.ports import CameraDriver
from agent.types import (
    BeamFlag,
    CameraFrame,
    CameraModel,
    Detection,
    DetectionSet,
    LaserScan,
    Pose2,
    RobotId,
    Role,
)
from sim_agent.benchmarks import camera as bench_camera
from sim_agent.run.lockstep import LockstepGame
from sim_agent.world.camera import SimCamera, SimCameraConfig, WorldView
from sim_agent.world.camera_render import (
    Distractor,
    MarkerPanel,
    RenderedRobot,
    render_frame,
    simulate_scan,
)
from sim_agent.world.camera_sensor import RenderedCameras

CAM = CameraModel()
HFOV = CAM.hfov_rad(0.0)
YELLOWISH = (40, 200, 230)
ORANGE = (0, 140, 255)


def room(width_m: float = 14.0, height_m: float = 10.0, inner_wall: bool = False) -> OccupancyGrid:
    """A walled rectangle; optionally a 2 m wall across x = 5 m, y ∈ [4, 6]."""
    res = 0.05
    data = np.zeros((round(height_m / res), round(width_m / res)), dtype=np.int8)
    data[[0, -1], :] = OCCUPIED
    data[:, [0, -1]] = OCCUPIED
    if inner_wall:
        data[round(4.0 / res) : round(6.0 / res), round(5.0 / res) : round(5.0 / res) + 2] = OCCUPIED
    return OccupancyGrid(data, res, 0.0, 0.0, name="room")


def evader_at(x: float, y: float) -> RenderedRobot:
    return RenderedRobot(Pose2(x, y, 0.3), marker=MarkerPanel())


def detect_scene(
    grid: OccupancyGrid,
    robot: Pose2,
    robots: list[RenderedRobot],
    distractors: tuple[Distractor, ...] = (),
    pan: float = 0.0,
    seed: int = 0,
    camera: CameraModel = CAM,
    laser_mount: Pose2 | None = None,
) -> DetectionSet:
    rng = np.random.default_rng(seed)
    m = camera.mount
    cam_pose = robot.compose(Pose2(m.x_m, m.y_m, m.theta_rad + pan))
    frame = render_frame(grid, cam_pose, HFOV, camera.width_px, camera.height_px, robots,
                         distractors, rng, camera_height_m=camera.height_m)
    scan = simulate_scan(grid, robot, robots, distractors, mount=laser_mount, n_beams=361, rng=rng)
    return MarkerDetector(camera).detect(frame.image, pan, scan=scan)


def truth_polar(robot: Pose2, target: Pose2) -> tuple[float, float]:
    local = robot.inverse().compose(target)
    return math.atan2(local.y_m, local.x_m), math.hypot(local.x_m, local.y_m)


@pytest.mark.parametrize("dist", [1.0, 2.0, 3.0, 5.0, 6.5, 8.0])
@pytest.mark.parametrize("side_deg", [-18.0, 0.0, 11.0])
def test_bearing_and_range_from_1_to_8_m(dist: float, side_deg: float) -> None:
    grid = room()
    robot = Pose2(1.5, 5.0, 0.0)
    a = math.radians(side_deg)
    target = Pose2(robot.x_m + dist * math.cos(a), robot.y_m + dist * math.sin(a), 0.0)
    dset = detect_scene(grid, robot, [evader_at(target.x_m, target.y_m)], seed=int(dist * 10))
    assert dset.detections, "marker not detected"
    best = dset.detections[0]
    bearing, rng_m = truth_polar(robot, target)
    assert abs(best.bearing_rad - bearing) <= math.radians(1.0)
    assert best.range_m is not None and abs(best.range_m - rng_m) <= 0.1 + 0.02 * rng_m
    assert best.confidence > 0.5


def test_pan_and_mount_offsets_are_taken_into_account() -> None:
    grid = room()
    robot = Pose2(3.0, 3.0, 0.4)
    camera = CameraModel(mount=Pose2(0.1, 0.05, 0.0))
    target = robot.compose(Pose2(2.0, 3.0, 0.0))  # ~56 deg to the left: needs the pan
    dset = detect_scene(grid, robot, [evader_at(target.x_m, target.y_m)], pan=0.9,
                        camera=camera, laser_mount=Pose2(0.15, 0.0, 0.0))
    bearing, rng_m = truth_polar(robot, target)
    best = dset.detections[0]
    assert dset.camera_pan_rad == pytest.approx(0.9)
    assert abs(best.bearing_rad - bearing) <= math.radians(1.0)
    assert best.range_m == pytest.approx(rng_m, abs=0.12)


def test_occluded_marker_is_not_reported() -> None:
    grid = room(inner_wall=True)
    robot = Pose2(2.0, 5.0, 0.0)
    evader = evader_at(8.0, 5.0)
    frame = render_frame(grid, robot, HFOV, 320, 240, [evader], rng=np.random.default_rng(1))
    assert frame.marker_pixels == (0,)
    dset = detect_scene(grid, robot, [evader])
    assert dset.detections == ()
    visible = detect_scene(room(), robot, [evader])  # same scene without the wall
    assert len(visible.detections) == 1


def test_marker_behind_the_camera_or_outside_the_view_is_not_reported() -> None:
    grid = room()
    robot = Pose2(6.0, 5.0, 0.0)
    for x, y in ((3.0, 5.0), (6.5, 8.0)):
        assert detect_scene(grid, robot, [evader_at(x, y)]).detections == ()


def test_another_robot_hides_the_marker() -> None:
    grid = room()
    robot = Pose2(1.5, 5.0, 0.0)
    blocker = RenderedRobot(Pose2(2.5, 5.0, 0.0), height_m=0.6)  # a tall body right in front
    dset = detect_scene(grid, robot, [evader_at(6.0, 5.0), blocker])
    assert dset.detections == ()


def distractor_scene() -> tuple[OccupancyGrid, Pose2, tuple[Distractor, ...]]:
    grid = room()
    robot = Pose2(1.5, 5.0, 0.0)
    distractors = (
        Distractor(7.0, 6.5, 0.3, 0.25, 1.0, YELLOWISH),  # poster well above the marker height
        Distractor(5.0, 3.8, 0.7, 0.5, 0.0, YELLOWISH),  # a big yellow box on the floor
        Distractor(4.0, 5.8, 0.25, 0.2, 0.3, ORANGE),  # marker-sized but orange
        Distractor(13.9, 7.0, 0.6, 0.9, 0.2, YELLOWISH),  # poster on the far wall
    )
    return grid, robot, distractors


def test_distractors_alone_are_rejected_or_low_confidence() -> None:
    grid, robot, distractors = distractor_scene()
    dset = detect_scene(grid, robot, [], distractors)
    assert all(d.confidence < 0.3 for d in dset.detections), dset.detections


def test_evader_wins_over_distractors() -> None:
    grid, robot, distractors = distractor_scene()
    target = Pose2(6.0, 4.6, 0.0)
    dset = detect_scene(grid, robot, [evader_at(target.x_m, target.y_m)], distractors)
    bearing, _ = truth_polar(robot, target)
    best = dset.detections[0]
    assert abs(best.bearing_rad - bearing) <= math.radians(1.0)
    others = dset.detections[1:]
    assert all(d.confidence < best.confidence - 0.3 for d in others)


MARKER_YELLOW = MarkerPanel().color_bgr
DULL_YELLOW = (30, 175, 205)


@pytest.mark.parametrize(
    "colour", [MARKER_YELLOW, YELLOWISH, DULL_YELLOW], ids=["marker-yellow", "yellowish", "dull-yellow"]
)
@pytest.mark.parametrize(
    "shape",
    [
        (6.0, 5.3, 0.25, 0.2, 1.0),  # marker-sized poster 0.6 m above the marker's height
        (4.0, 6.2, 0.7, 0.5, 0.0),  # a big box on the floor
        (13.9, 5.5, 0.6, 0.9, 0.2),  # a big poster on the far wall
        (4.0, 5.6, 0.25, 0.2, 0.0),  # marker-sized tile on the floor
    ],
    ids=["high-poster", "floor-box", "far-poster", "floor-tile"],
)
def test_marker_coloured_distractor_with_the_wrong_geometry_loses(
    colour: tuple[int, int, int], shape: tuple[float, float, float, float, float]
) -> None:
    """Colour alone makes no detection: in the marker's own yellow too, a distractor of the wrong
    size or height is rejected or scored far below the evader, alone or beside it."""
    grid, robot = room(), Pose2(1.5, 5.0, 0.0)
    distractor = Distractor(*shape, colour)
    alone = detect_scene(grid, robot, [], (distractor,))
    assert all(d.confidence < 0.3 for d in alone.detections), alone.detections
    target = Pose2(6.0, 4.6, 0.0)
    both = detect_scene(grid, robot, [evader_at(target.x_m, target.y_m)], (distractor,))
    bearing, _ = truth_polar(robot, target)
    best = both.detections[0]
    assert abs(best.bearing_rad - bearing) <= math.radians(1.0) and best.confidence > 0.5
    assert all(d.confidence < best.confidence - 0.3 for d in both.detections[1:])


# --- laser support: posters on walls, evaders near walls or behind teammates -----------------

FAR_WALL_X = 13.95  # inner face of room()'s east wall


def _reported(dset: DetectionSet) -> list[tuple[float, float | None, float]]:
    return [(round(math.degrees(d.bearing_rad), 1), d.range_m, round(d.confidence, 2))
            for d in dset.detections]


@pytest.mark.parametrize("dist", [1.5, 3.0, 5.0, 7.0])
@pytest.mark.parametrize("gap", [0.05, 0.3])
@pytest.mark.parametrize("lateral", [0.0, 1.0])
def test_marker_coloured_poster_on_a_wall_at_marker_height_is_not_reported(
    dist: float, gap: float, lateral: float
) -> None:
    """A poster of the marker's own colour, size and height, ``gap`` in front of a wall: colour,
    shape, size and row all fit, but the laser at its bearing sees a long wall, not a robot."""
    px = FAR_WALL_X - gap
    robot = Pose2(px - dist, 5.0, 0.0)
    poster = Distractor(px, 5.0 + lateral, 0.25, 0.2, 0.3, MARKER_YELLOW)
    dset = detect_scene(room(), robot, [], (poster,), pan=math.atan2(lateral, dist))
    assert all(d.confidence < 0.5 for d in dset.detections), _reported(dset)


@pytest.mark.parametrize("view_deg", [20.0, 35.0, 60.0])
@pytest.mark.parametrize("dist", [3.0, 6.0])
def test_poster_on_a_wall_seen_at_an_angle_is_not_reported(view_deg: float, dist: float) -> None:
    """The same poster on a side wall seen obliquely: neighbouring beams on the wall are far apart
    in range (grazing), yet the returns continue a straight line, so it is still a wall."""
    py = 9.95 - 0.2
    a = math.radians(view_deg)
    robot = Pose2(7.0 - dist * math.cos(a), py - dist * math.sin(a), a)
    poster = Distractor(7.0, py, 0.25, 0.2, 0.3, MARKER_YELLOW)
    dset = detect_scene(room(), robot, [], (poster,))
    assert all(d.confidence < 0.5 for d in dset.detections), _reported(dset)


@pytest.mark.parametrize(
    ("size", "bottom"),
    [((0.12, 0.1), 0.35), ((0.5, 0.4), 0.2), ((0.25, 0.25), 0.15)],
    ids=["small-looks-beyond-the-wall", "big-looks-nearer", "low-poster-on-the-laser-plane"],
)
def test_posters_whose_size_disagrees_with_the_laser_stay_low(
    size: tuple[float, float], bottom: float
) -> None:
    """A poster that looks farther than the wall it hangs on (the 'occluder' is a wall: nothing
    stands behind it), one that looks much nearer than the laser says (a printed, far blob), and
    one low enough that the laser sees it as a bump on the wall: none is reported."""
    robot = Pose2(FAR_WALL_X - 0.1 - 4.0, 5.0, 0.0)
    poster = Distractor(FAR_WALL_X - 0.1, 5.0, *size, bottom, MARKER_YELLOW)
    dset = detect_scene(room(), robot, [], (poster,))
    assert all(d.confidence < 0.5 for d in dset.detections), _reported(dset)


@pytest.mark.parametrize("dist", [1.5, 3.0, 5.0, 7.5])
@pytest.mark.parametrize("lateral", [0.0, 2.0])
def test_evader_close_to_a_wall_keeps_its_confidence(dist: float, lateral: float) -> None:
    """An evader whose centre is 0.25 m from the wall behind it (its front ~0.45 m nearer than
    the wall) stands out of the wall in the laser: detected, laser-ranged, confident; the same
    scene with a poster at the same spot instead is not."""
    ex = FAR_WALL_X - 0.25
    robot = Pose2(ex - dist, 5.0, 0.0)
    evader = evader_at(ex, 5.0 + lateral)
    pan = math.atan2(lateral, dist)
    dset = detect_scene(room(), robot, [evader], pan=pan, seed=int(dist * 10))
    bearing, rng_m = truth_polar(robot, evader.pose)
    best = dset.detections[0]
    assert abs(best.bearing_rad - bearing) <= math.radians(1.0) and best.confidence > 0.5
    assert best.range_m is not None and abs(best.range_m - rng_m) <= 0.1 + 0.02 * rng_m
    poster = Distractor(ex, 5.0 + lateral, 0.25, 0.2, 0.3, MARKER_YELLOW)
    alone = detect_scene(room(), robot, [], (poster,), pan=pan, seed=int(dist * 10))
    assert all(d.confidence < 0.5 for d in alone.detections), _reported(alone)


@pytest.mark.parametrize("dist", [1.5, 3.0, 6.0])
def test_evader_beside_a_teammate_or_along_a_wall_is_reported(dist: float) -> None:
    """At a capture the evader stands next to a pursuer, or it drives along a wall: its laser
    cluster touches something of its own depth on one side but it is still a robot."""
    robot = Pose2(1.5, 5.0, 0.0)
    evader = evader_at(1.5 + dist, 5.0)
    for lateral in (0.46, -0.5):
        mate = RenderedRobot(Pose2(1.5 + dist, 5.0 + lateral, 0.0))
        best = detect_scene(room(), robot, [evader, mate], seed=int(dist * 10)).detections[0]
        assert best.confidence > 0.5 and best.bearing_rad == pytest.approx(0.0, abs=0.01)
        assert best.range_m == pytest.approx(dist, abs=0.1)
    robot = Pose2(1.5, 9.95 - 0.55, 0.0)
    evader = evader_at(1.5 + dist, 9.95 - 0.25)  # centre 0.25 m from the north wall
    bearing, rng_m = truth_polar(robot, evader.pose)
    best = detect_scene(room(), robot, [evader], pan=bearing, seed=int(dist * 10)).detections[0]
    assert best.confidence > 0.5 and abs(best.bearing_rad - bearing) <= math.radians(1.0)
    assert best.range_m == pytest.approx(rng_m, abs=0.1)


@pytest.mark.parametrize("dist", [1.5, 3.0, 4.5])
def test_robot_bulge_finds_robots_touching_something_not_walls(dist: float) -> None:
    """Two robots touching make one long laser cluster; the returns at the evader's bearing
    still bulge like its round front, which a flat wall's never do."""
    cfg = MarkerConfig()
    robot = Pose2(1.5, 5.0, 0.0)
    pair = [RenderedRobot(Pose2(1.5 + dist, 5.0, 0.0)), RenderedRobot(Pose2(1.55 + dist, 5.4, 0.0))]
    for seed in range(3):
        scan = simulate_scan(room(), robot, pair, n_beams=181, rng=np.random.default_rng(seed))
        assert robot_bulge(ScanPoints.from_scan(scan), 0.0, cfg)
        wall = simulate_scan(room(), Pose2(FAR_WALL_X - dist, 5.0, 0.0), n_beams=181,
                             rng=np.random.default_rng(seed))
        assert not robot_bulge(ScanPoints.from_scan(wall), 0.0, cfg)


@pytest.mark.parametrize("evader_dist", [3.0, 5.0, 7.0])
@pytest.mark.parametrize("mate_frac", [0.25, 0.5])
@pytest.mark.parametrize("lateral", [0.0, 0.15, -0.3])
def test_evader_partly_hidden_by_a_teammate_in_front_is_still_reported(
    evader_dist: float, mate_frac: float, lateral: float
) -> None:
    """A teammate stands between the camera and the evader: the marker shows above its body but
    the laser at that bearing hits the teammate. The evader is still reported, near its true
    position: at the size-implied range with a σ that covers the error when the laser cannot see
    it at all, at its own laser range when beams past the teammate reach its body."""
    robot = Pose2(1.5, 5.0, 0.0)
    evader = evader_at(robot.x_m + evader_dist, 5.0)
    mate = RenderedRobot(Pose2(robot.x_m + max(1.2, mate_frac * evader_dist), 5.0 + lateral, 0.0))
    dset = detect_scene(room(), robot, [evader, mate], seed=int(evader_dist * 10 + lateral * 100))
    bearing, _ = truth_polar(robot, evader.pose)
    best = dset.detections[0]
    assert abs(best.bearing_rad - bearing) <= math.radians(1.0) and best.confidence >= 0.5
    assert best.range_m is not None
    xy, _ = detection_to_map(robot, best.bearing_rad, best.range_m, best.sigma_bearing_rad,
                             best.sigma_range_m)
    err = math.hypot(xy[0] - evader.pose.x_m, xy[1] - evader.pose.y_m)
    assert err < 0.5
    assert err <= 2.0 * best.sigma_range_m + 0.02, (err, best.sigma_range_m)


def test_evader_behind_a_teammate_gets_a_wider_range_sigma() -> None:
    """Size-implied ranges are coarser than laser ranges, and the detection says so."""
    robot = Pose2(1.5, 5.0, 0.0)
    evader = evader_at(7.5, 5.0)
    free = detect_scene(room(), robot, [evader]).detections[0]
    mate = RenderedRobot(Pose2(3.5, 5.0, 0.0))
    hidden = detect_scene(room(), robot, [evader, mate]).detections[0]
    assert hidden.sigma_range_m >= 2.0 * free.sigma_range_m
    assert 0.5 <= hidden.confidence < free.confidence


def _support(robots: list[RenderedRobot], robot: Pose2, bearing: float, grid: OccupancyGrid | None = None
             ) -> LaserSupport | None:
    scan = simulate_scan(grid or room(), robot, robots, n_beams=181, rng=np.random.default_rng(0))
    return laser_support(ScanPoints.from_scan(scan), bearing, MarkerConfig())


@pytest.mark.parametrize("dist", [1.0, 3.0, 6.0, 7.5])
def test_laser_support_robot_in_front_of_a_wall_versus_the_wall(dist: float) -> None:
    """1 deg beams (0.13 m apart at 7.5 m): a robot 0.25 m from the wall behind it is a short,
    free-standing cluster; the wall beside it is a long surface."""
    robot = Pose2(FAR_WALL_X - 0.25 - dist, 5.0, 0.0)
    body = RenderedRobot(Pose2(FAR_WALL_X - 0.25, 5.0, 0.0))
    sup = _support([body], robot, 0.0)
    assert sup is not None and sup.score == 1.0, sup
    assert 0.2 <= sup.width_m <= 0.6
    wall = _support([body], robot, math.atan2(1.0, dist + 0.25))
    assert wall is not None and wall.score == MarkerConfig().wall_support, wall
    bare = _support([], robot, 0.0)
    assert bare is not None and bare.score == MarkerConfig().wall_support, bare


def test_laser_support_of_a_grazing_wall_and_of_a_gap() -> None:
    """A wall seen nearly edge-on (range steps of ~0.5 m between beams) is still one surface; a
    bit of far wall seen between two robots is no free-standing object."""
    robot = Pose2(1.0, 9.95 - 0.6, 0.0)  # looking along the north wall, 0.6 m from it
    sup = _support([], robot, math.atan2(0.6, 6.0))
    assert sup is not None and sup.score == MarkerConfig().wall_support, sup
    robot = Pose2(FAR_WALL_X - 6.0, 5.0, 0.0)
    pair = [RenderedRobot(Pose2(FAR_WALL_X - 4.0, 5.0 + dy, 0.0)) for dy in (-0.3, 0.3)]
    gap = _support(pair, robot, 0.0)
    assert gap is not None and gap.sides == (SIDE_NEARER, SIDE_NEARER)
    assert gap.score == MarkerConfig().wedged_support


def test_without_laser_the_range_is_none() -> None:
    grid, robot, _ = distractor_scene()
    img = render_frame(grid, robot, HFOV, 320, 240, [evader_at(5.0, 5.3)],
                       rng=np.random.default_rng(3)).image
    dset = MarkerDetector().detect(img, 0.0)
    best = dset.detections[0]
    assert best.range_m is None and best.confidence > 0.5
    assert best.bearing_rad == pytest.approx(math.atan2(0.3, 3.5), abs=math.radians(1.0))


def test_colour_threshold_is_configurable() -> None:
    grid = room()
    robot = Pose2(1.5, 5.0, 0.0)
    red = RenderedRobot(Pose2(4.0, 5.0, 0.0), marker=MarkerPanel(color_bgr=(30, 30, 220)))
    img = render_frame(grid, robot, HFOV, 320, 240, [red]).image
    assert MarkerDetector().detect(img, 0.0).detections == ()
    red_cfg = MarkerConfig(hsv_low=(0, 120, 80), hsv_high=(8, 255, 255))
    assert len(MarkerDetector(config=red_cfg).detect(img, 0.0).detections) == 1


def test_detect_is_fast_enough() -> None:
    grid, robot, distractors = distractor_scene()
    img = render_frame(grid, robot, HFOV, 320, 240, [evader_at(6.0, 4.6)], distractors,
                       np.random.default_rng(0)).image
    scan = simulate_scan(grid, robot, [evader_at(6.0, 4.6)])
    det = MarkerDetector()
    times = []
    for _ in range(30):
        t0 = time.perf_counter()
        det.detect(img, 0.0, scan=scan)
        times.append(time.perf_counter() - t0)
    assert float(np.median(times)) <= 0.005


def test_corridor_map_renders_and_detects() -> None:
    grid = load_map("corridor")
    robot = Pose2(1.5, 7.0, 0.0)
    evader = evader_at(6.0, 7.2)
    dset = detect_scene(grid, robot, [evader])
    bearing, rng_m = truth_polar(robot, evader.pose)
    assert abs(dset.detections[0].bearing_rad - bearing) <= math.radians(1.0)
    assert dset.detections[0].range_m == pytest.approx(rng_m, abs=0.15)


# --- range from the laser ------------------------------------------------------------------


def make_scan(ranges: list[float], mount: Pose2 | None = None, flags: list[int] | None = None,
              max_range: float = 8.0) -> LaserScan:
    n = len(ranges)
    return LaserScan(0.0, -math.pi / 2, math.pi / (n - 1), np.array(ranges), max_range,
                     None if flags is None else np.array(flags, dtype=np.uint8),
                     mount or Pose2(0.0, 0.0, 0.0))


def test_range_from_scan_median_and_invalid_beams() -> None:
    ranges = [5.0] * 181
    ranges[88:93] = [2.01, 2.02, 0.1, 0.5, 1.99]  # straight ahead ~2 m, a spike, a dazzled beam
    flags = [BeamFlag.OK] * 181
    flags[90] = BeamFlag.DAZZLE
    scan = make_scan(ranges, flags=flags)
    assert range_from_scan(scan, 0.0, half_width_rad=math.radians(2.5)) == pytest.approx(2.0)
    assert range_from_scan(make_scan([8.0] * 181), 0.0) is None  # all at max range


def test_range_from_scan_handles_sensor_parallax() -> None:
    # Laser 0.3 m ahead of the camera; target 2 m from the camera at 30 deg left.
    cam = Pose2(0.0, 0.0, 0.0)
    laser = Pose2(0.3, 0.0, 0.0)
    tx, ty = 2.0 * math.cos(math.radians(30)), 2.0 * math.sin(math.radians(30))
    n = 721
    angles = -math.pi / 2 + np.arange(n) * math.pi / (n - 1)
    want = math.atan2(ty, tx - 0.3)
    ranges = np.where(np.abs(angles - want) < math.radians(1.5), math.hypot(tx - 0.3, ty), 6.0)
    scan = LaserScan(0.0, -math.pi / 2, math.pi / (n - 1), ranges, 8.0, mount=laser)
    got = range_from_scan(scan, math.radians(30), cam, half_width_rad=math.radians(0.5))
    assert got == pytest.approx(2.0, abs=0.01)


# --- map position and covariance -------------------------------------------------------------


def test_detection_to_map_position_and_covariance() -> None:
    pose = Pose2(1.0, 2.0, math.pi / 2)
    xy, cov = detection_to_map(pose, 0.0, 3.0, 0.01, 0.05)
    assert xy == pytest.approx([1.0, 5.0])
    # Range error along world y, bearing error (3 m × 0.01 rad) along world x.
    assert cov == pytest.approx(np.diag([(3.0 * 0.01) ** 2, 0.05**2]), abs=1e-12)
    _, cov_pose = detection_to_map(pose, 0.0, 3.0, 0.01, 0.05, np.diag([0.01, 0.02, 0.001]))
    assert cov_pose[0, 0] == pytest.approx(0.03**2 + 0.01 + 9.0 * 0.001)
    assert cov_pose[1, 1] == pytest.approx(0.05**2 + 0.02)


def test_detection_to_map_covariance_matches_monte_carlo() -> None:
    rng = np.random.default_rng(5)
    pose = Pose2(-1.0, 0.5, 0.7)
    b, r, sb, sr = 0.4, 4.0, 0.02, 0.1
    _, cov = detection_to_map(pose, b, r, sb, sr)
    bs = b + sb * rng.standard_normal(200_000)
    rs = r + sr * rng.standard_normal(200_000)
    pts = np.stack([rs * np.cos(bs + pose.theta_rad), rs * np.sin(bs + pose.theta_rad)])
    assert np.cov(pts) == pytest.approx(cov, rel=0.05, abs=1e-4)


def test_camera_model_field_of_view() -> None:
    cam = CameraModel(hfov_wide_rad=math.radians(60.0), zoom_ratio=10.0)
    assert cam.hfov_rad(0.0) == pytest.approx(math.radians(60.0))
    assert math.tan(cam.hfov_rad(1.0) / 2) == pytest.approx(math.tan(math.radians(30.0)) / 10)
    assert cam.column_bearing(cam.cx_px, 0.25) == pytest.approx(0.25)
    assert cam.column_bearing(0.0, 0.0) > 0.0  # left edge of the image is CCW


# --- the simulated camera driver --------------------------------------------------------------


def test_sim_camera_frames_carry_the_pan_they_were_taken_at() -> None:
    """The simulated camera yields images only; the agent's perception stage finds the marker
    in them with the laser scan, and the pedestal follows point() at its slew rate."""
    grid = room()
    state = {"t": 0.0}
    robot = Pose2(1.5, 5.0, 0.0)
    evader = evader_at(4.0, 6.8)  # ~36 deg left: outside the 48.8 deg view at pan 0
    scan = simulate_scan(grid, robot, [evader], n_beams=361)

    def world() -> WorldView:
        state["t"] += 0.25
        return WorldView(state["t"], grid, robot, [evader], ())

    cam = SimCamera(world, SimCameraConfig(), seed=1)
    assert isinstance(cam, CameraDriver)
    perception = MarkerPerception()
    cam.point(0.0, 0.0, 0.0)
    (first,) = cam.poll()
    assert isinstance(first, CameraFrame) and first.pan_rad == 0.0 and first.stamp_s == 0.25
    assert not first.image.flags.writeable and first.optics == SimCameraConfig().camera
    assert perception.detect(first, scan).detections == ()
    cam.point(0.6, 0.0, 0.0)
    seen, pans = [], []
    for _ in range(6):
        for frame in cam.poll():
            pans.append(frame.pan_rad)
            seen += perception.detect(frame, scan).detections
    assert pans == sorted(pans) and pans[-1] == pytest.approx(0.6)  # slewing at 80 deg/s
    bearing, rng_m = truth_polar(robot, evader.pose)
    assert seen and abs(seen[-1].bearing_rad - bearing) <= math.radians(1.0)
    assert seen[-1].range_m == pytest.approx(rng_m, abs=0.15)
    cam.close()
    assert cam.poll() == []


def test_sim_camera_respects_the_frame_period_and_reports_faults() -> None:
    grid = room()
    times = iter([0.0, 0.05, 0.1, 0.25])

    def world() -> WorldView:
        return WorldView(next(times), grid, Pose2(2.0, 5.0, 0.0))

    cam = SimCamera(world)
    assert [len(cam.poll()) for _ in range(4)] == [1, 0, 0, 1]
    assert cam.poll() == [] and cam.fault is not None  # the iterator is exhausted


@pytest.mark.parametrize(("tilt", "zoom"), [(0.0, 0.5), (0.15, 0.0), (-0.03, 0.3)])
def test_sim_camera_with_zoom_and_tilt(tilt: float, zoom: float) -> None:
    grid = room()
    robot = Pose2(1.5, 5.0, 0.0)
    evader = evader_at(8.5, 5.2)  # 1.6 deg left: inside the 8 deg view at zoom 0.5
    scan = simulate_scan(grid, robot, [evader], n_beams=361)
    stamps = iter(np.arange(0.0, 100.0, 1.0))

    def world() -> WorldView:
        return WorldView(float(next(stamps)), grid, robot, [evader], ())

    cam = SimCamera(world, SimCameraConfig(tilt_limits_rad=(-0.5, 0.5)), seed=2)
    cam.point(0.0, tilt, zoom)
    for _ in range(3):
        (frame,) = cam.poll()
    assert (frame.tilt_rad, frame.zoom) == pytest.approx((tilt, zoom))
    dset = MarkerPerception().detect(frame, scan)
    assert dset.fov_rad == pytest.approx(CAM.hfov_rad(zoom))
    bearing, rng_m = truth_polar(robot, evader.pose)
    best = dset.detections[0]
    assert abs(best.bearing_rad - bearing) <= math.radians(0.5)
    assert best.range_m == pytest.approx(rng_m, abs=0.15) and best.confidence > 0.5


# --- camera detection in whole lock-step games and the benchmark's scoring ------------------------


@pytest.mark.slow  # a whole game: over 5 s
def test_lockstep_game_with_camera_detection_ends_in_capture() -> None:
    """``--detector camera``: the world hands the pursuers rendered frames, each pursuer's
    perception stage detects the marker (the camera's 48.8 deg view, not the oracle's 60 deg)
    with its own laser scan, the sightings point at the true evader and carry laser ranges,
    and the game ends in capture without collisions."""
    cfg = load_config(None, sim={"seed": 3, "detector": "camera"}, game={"max_time_s": 300.0})
    game = LockstepGame(cfg)
    world = game.world
    assert isinstance(world.cameras, RenderedCameras)
    delivered: list[DetectionSet] = []
    on_target: list[float] = []
    ranged: list[bool] = []

    class Recording:
        def __init__(self, rid: RobotId, inner: MarkerPerception) -> None:
            self.rid, self.inner = rid, inner

        def detect(self, frame: CameraFrame, scan: LaserScan | None) -> DetectionSet:
            ds = self.inner.detect(frame, scan)
            delivered.append(ds)
            evader = next(r.pose for r in world.robots.values() if r.rid.role is Role.EVADER)
            bearing, _ = truth_polar(world.robots[self.rid].pose, evader)
            for d in ds.detections:
                if d.confidence >= cfg.game.min_detection_confidence:
                    on_target.append(abs(math.remainder(d.bearing_rad - bearing, math.tau)))
                    ranged.append(d.range_m is not None)
            return ds

    for rid, runner in game.runners.items():
        if rid.role is Role.PURSUER:
            ctx = runner.state.ctx
            runner.state = replace(runner.state, ctx=replace(ctx, perception=Recording(rid, ctx.perception)))
    r = game.run()
    assert r.captured and r.reason == "capture", r
    assert r.robot_robot_collisions == 0 and r.robot_wall_collisions == 0
    assert len(delivered) >= 2 * 0.9 * r.sim_time_s / cfg.sim.camera_period_s  # both pursuers
    assert all(ds.fov_rad == pytest.approx(CAM.hfov_rad(0.0)) for ds in delivered)
    hits = [e for e in on_target if e <= math.radians(1.0)]
    assert len(hits) >= 20 and len(hits) >= 0.5 * len(on_target)
    assert sum(ranged) >= 0.8 * len(ranged)  # the laser gives the sightings their range


def test_bench_scores_true_and_false_positives() -> None:
    """The benchmark's per-frame scoring: a visible evader matched, a hidden one not a positive,
    a detection elsewhere a false positive (and one on a distractor counted as such)."""
    robot = Pose2(1.0, 1.0, 0.0)
    evader = evader_at(5.0, 1.0)
    scoring = bench_camera.Scoring(0.5, math.radians(3.0), 8.0)
    f = CAM.focal_px(0.0)
    full = int((f * 0.25 / 4.0) * (f * 0.2 / 4.0))
    hit = Detection(math.radians(0.5), 3.78, 0.9)  # 0.5 deg off, 0.22 m short
    off = Detection(math.radians(20.0), 3.0, 0.8)
    poster = Distractor(1.0 + 3.0 * math.cos(math.radians(20.0)), 1.0 + 3.0 * math.sin(math.radians(20.0)),
                        0.3, 0.2)
    ds = DetectionSet(0.0, (hit, off, Detection(0.0, 4.0, 0.2)))
    o = bench_camera.score(CAM, robot, evader, full, ds, scoring, (poster,))
    assert o.visible and o.true_positive and o.false_positives == 1 and o.false_on_distractors == 1
    assert o.bearing_error_rad == pytest.approx(math.radians(0.5))
    assert o.position_error_m == pytest.approx(math.hypot(4.0 - 3.78 * math.cos(math.radians(0.5)),
                                                          3.78 * math.sin(math.radians(0.5))))
    hidden = bench_camera.score(CAM, robot, evader, 0, DetectionSet(0.0, (hit,)), scoring)
    assert not hidden.visible and not hidden.true_positive and hidden.false_positives == 1
    half = bench_camera.score(CAM, robot, evader, full // 4, DetectionSet(0.0, (hit,)), scoring)
    assert (half.visible, half.true_positive, half.false_positives) == (False, False, 0)


@pytest.mark.slow  # a few seconds: the fast tier stays under two minutes
def test_bench_game_mode_scores_every_frame_and_leaves_the_game_unchanged() -> None:
    """``bench_camera --games``: the timed, scoring detector does not change the game; every
    frame of both pursuers is scored, and the evader is seen in some of them."""
    args = argparse.Namespace(pursuers=2, distractors=None, map="corridor", max_time=20.0,
                              prior_map="corridor", localization="truth")
    run = bench_camera.play_game(0, args, bench_camera.Scoring(0.5, math.radians(3.0), 8.0))
    game = {"max_time_s": 20.0, "prior_map": "corridor"}  # the detector's test, on the known map
    cfg = load_config(None, sim={"seed": 0, "detector": "camera"}, game=game)
    plain = asdict(LockstepGame(cfg).run())
    assert run.sim_time_s == plain["sim_time_s"] and run.capture_time_s == plain["capture_time_s"]
    assert len(run.outcomes) >= 2 * 0.9 * run.sim_time_s / cfg.sim.camera_period_s
    assert any(o.true_positive for o in run.outcomes)
    assert all(o.detect_s > 0.0 and o.render_s > 0.0 for o in run.outcomes)
