"""People walking in the simulated world (``sim.people``): motion, sensors, contacts, plumbing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.cli import _config_from_args, build_parser, main
from agent.config import MAX_SIM_PEOPLE, Config, ConfigError, RobotConfig, SimConfig, load_config
from agent.estimation.perception.markers import MarkerConfig, threshold_marker
from agent.maps.loader import load_map
from agent.types import DetectionSet, Pose2, RobotId, Role
from sim_agent.run.launcher import _child_args, summary
from sim_agent.run.lockstep import LockstepGame, setup_world
from sim_agent.world.camera_render import MarkerPanel, render_frame
from sim_agent.world.people import MARKER_LIKE_SHIRTS, SHIRTS, START_AWAY_M, Person
from sim_agent.world.referee import GameResult, Referee
from sim_agent.world.simulator import DT_S, World
from tests.worlds import box_room

P1, P2, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)


def box_world(robots: list[tuple[RobotId, Pose2]], people: int = 1, **sim: object) -> World:
    sim = {"detector": "oracle", **sim}
    cfg = SimConfig(odometry_error=0.0, laser_noise_m=0.0, people=people, seed=5, **sim)  # type: ignore[arg-type]  # SimConfig fields
    return World(box_room(), robots, cfg, RobotConfig(), np.random.default_rng(0))


def stand(q: Person, x: float, y: float, radius_m: float = 0.25) -> None:
    """Put a person at (x, y), standing still for the rest of the test."""
    q.x_m, q.y_m, q.radius_m, q.path, q.pause_s = x, y, radius_m, [], 1e9


def walk(q: Person, x: float, y: float, to: tuple[float, float], speed_mps: float = 0.8) -> None:
    """Put a person at (x, y) walking straight to ``to``, not noticing robots."""
    q.x_m, q.y_m, q.path, q.pause_s, q.speed_mps, q.attentive = x, y, [to], 0.0, speed_mps, False


def people_state(w: World) -> list[tuple[float, ...]]:
    return [(q.pid, q.x_m, q.y_m, q.vx_mps, q.vy_mps, q.radius_m) for q in w.people]


def drive(w: World, k: int) -> None:
    """Give every robot a seeded-looking but deterministic wandering command."""
    for i, rid in enumerate(sorted(w.robots)):
        w.command(rid, 0.35, 0.6 * math.sin(0.03 * k + 1.7 * i))


def corridor_world(people: int, seed: int = 3, map_name: str = "corridor") -> World:
    cfg = load_config(None, sim={"seed": seed, "people": people}, game={"map": map_name})
    world, _ = setup_world(cfg, load_map(map_name, cfg.sim.map_resolution_m))
    return world


# ---------------------------------------------------------------- motion


def test_people_are_seeded_and_deterministic() -> None:
    """One seed gives the same walkers and walks; another seed other ones. Radii, speeds and
    heights are in their ranges, starts are on free space away from the robots, and the
    reported velocity is the last step's displacement."""
    a, b, c = corridor_world(6), corridor_world(6), corridor_world(6, seed=4)
    starts = [(r.pose.x_m, r.pose.y_m) for r in a.robots.values()]
    for q in a.people:
        assert 0.2 <= q.radius_m <= 0.3 and 0.3 <= q.speed_mps <= 1.2 and 1.5 <= q.height_m <= 1.8
        assert min(math.dist((q.x_m, q.y_m), s) for s in starts) >= START_AWAY_M
        assert a.crowd.clearance_at(q.x_m, q.y_m) >= q.radius_m
    assert len({q.pid for q in a.people}) == 6
    start = [(q.x_m, q.y_m) for q in a.people]
    for _ in range(300):
        before = [(q.x_m, q.y_m) for q in a.people]
        for w in (a, b, c):
            w.step()
        for q, (x0, y0) in zip(a.people, before, strict=True):
            assert (q.x_m - x0, q.y_m - y0) == pytest.approx((q.vx_mps * DT_S, q.vy_mps * DT_S), abs=1e-12)
            assert math.hypot(q.vx_mps, q.vy_mps) <= q.speed_mps + 1e-9
    assert people_state(a) == people_state(b)
    assert people_state(a) != people_state(c)
    assert sum(math.hypot(q.x_m - x, q.y_m - y) > 1.0 for q, (x, y) in zip(a.people, start, strict=True)) >= 4


@pytest.mark.parametrize("map_name", ["corridor", "office"])
def test_people_stay_in_free_space_and_never_overlap_robots(map_name: str, shared_dir: Path) -> None:
    """600 steps with 8 walkers among wandering robots: every person keeps its radius from the
    walls (and never steps over one), and no robot and person ever overlap."""
    spec = "corridor" if map_name == "corridor" else str(shared_dir / "data" / "maps" / "aria" / "office.map")
    w = corridor_world(8, seed=2, map_name=spec)
    occ = w.grid.occupied()
    walked = 0.0
    for k in range(600):
        before = [(q.x_m, q.y_m) for q in w.people]
        drive(w, k)
        w.step()
        for q, (x0, y0) in zip(w.people, before, strict=True):
            assert w.crowd.clearance_at(q.x_m, q.y_m) >= q.radius_m
            t = np.linspace(0.0, 1.0, 8)
            row, col = w.grid.to_cell(x0 + (q.x_m - x0) * t, y0 + (q.y_m - y0) * t)
            assert not occ[row, col].any()
            walked += math.hypot(q.x_m - x0, q.y_m - y0)
            for r in w.robots.values():
                assert math.hypot(r.pose.x_m - q.x_m, r.pose.y_m - q.y_m) >= r.radius_m + q.radius_m - 1e-9
    assert walked > 8 * 10.0  # they really walk (pauses included)


# ---------------------------------------------------------------- sensors


def test_the_laser_sees_a_person_as_a_disc() -> None:
    """Beams toward a person end on its disc, at the analytic distance."""
    w = box_world([(P1, Pose2(2.0, 3.0, 0.0))])
    stand(w.people[0], 5.0, 3.4, radius_m=0.25)
    s = w.scan(P1)
    b = s.bearings_rad
    dx, dy = 5.0 - 2.0, 3.4 - 3.0
    along = dx * np.cos(b) + dy * np.sin(b)
    perp2 = dx * dx + dy * dy - along**2
    on = (along > 0) & (perp2 < 0.25**2)
    assert on.sum() >= 5
    expect = along[on] - np.sqrt(0.25**2 - perp2[on])
    assert s.ranges_m[on] == pytest.approx(expect, abs=1e-9)
    # the beam at the person's bearing: the distance to the disc
    k = int(np.argmin(np.abs(b - math.atan2(dy, dx))))
    assert s.ranges_m[k] == pytest.approx(along[k] - math.sqrt(0.25**2 - perp2[k]), abs=1e-9)
    assert s.ranges_m[k] < math.hypot(dx, dy)
    beside = ~on & (np.abs(b - math.atan2(dy, dx)) < 0.3)
    assert beside.sum() >= 10 and np.all(s.ranges_m[beside] > 4.0)  # past its edges: the far wall


def test_a_person_between_pursuer_and_evader_blocks_the_oracle_detection() -> None:
    w = box_world([(P1, Pose2(2.0, 3.0, 0.0)), (E0, Pose2(6.0, 3.0, 0.0))])
    q = w.people[0]
    stand(q, 4.0, 4.8)
    seen = w.camera(P1)
    assert isinstance(seen, DetectionSet) and len(seen.detections) == 1
    stand(q, 4.0, 3.1)  # off the line by less than its radius
    seen = w.camera(P1)
    assert isinstance(seen, DetectionSet) and seen.detections == ()
    stand(q, 4.0, 3.4)  # off the line by more than its radius
    seen = w.camera(P1)
    assert isinstance(seen, DetectionSet) and len(seen.detections) == 1


def _evader_marker_pixels(w: World) -> int:
    assert w.cameras is not None
    view = w.cameras.view(P1)
    frame = render_frame(view.grid, view.pose, math.radians(48.8), 320, 240, view.others, view.distractors)
    i = next(k for k, o in enumerate(view.others) if o.marker is not None)
    return frame.marker_pixels[i]


def test_the_rendered_camera_shows_a_person_hiding_the_marker() -> None:
    """A walker between the camera and the evader covers the marker (ground-truth pixels and
    the marker detector's colour threshold); beside the line of sight it does not, and it is
    drawn person-height in its shirt colour."""
    robots = [(P1, Pose2(2.0, 3.0, 0.0)), (E0, Pose2(6.0, 3.0, 0.0))]
    w = box_world(robots, detector="camera", distractors=0)
    q = w.people[0]
    stand(q, 4.0, 5.0)
    q.shirt_bgr = (160, 40, 40)  # blue
    assert _evader_marker_pixels(w) > 50
    frame = w.camera(P1)
    assert frame is not None and not isinstance(frame, DetectionSet)
    clear_mask = threshold_marker(np.asarray(frame.image), MarkerConfig())
    assert (clear_mask > 0).sum() > 50
    stand(q, 4.0, 3.0)
    assert _evader_marker_pixels(w) == 0
    w2 = box_world(robots, detector="camera", distractors=0)
    stand(w2.people[0], 4.0, 3.0)
    w2.people[0].shirt_bgr = (160, 40, 40)
    frame2 = w2.camera(P1)
    assert frame2 is not None and not isinstance(frame2, DetectionSet)
    img = np.asarray(frame2.image)
    assert (threshold_marker(img, MarkerConfig()) > 0).sum() == 0
    # the body: the image centre column is shirt-blue well above the camera (1.5 m+ tall person)
    column = img[:, 160].astype(int)
    blue = (column[:, 0] > column[:, 2] + 60)
    assert blue.sum() > 30


def test_some_shirts_are_in_the_marker_colour_band_and_others_not() -> None:
    """The hard case for the tracker: marker-hued shirts pass the detector's HSV threshold (as
    the marker does); ordinary clothes do not."""
    cfg = MarkerConfig()
    lo, hi = np.array(cfg.hsv_low), np.array(cfg.hsv_high)

    def in_band(bgr: tuple[int, int, int]) -> bool:
        hsv = cv2.cvtColor(np.array([[bgr]], np.uint8), cv2.COLOR_BGR2HSV)[0, 0]
        return bool(np.all(hsv >= lo) and np.all(hsv <= hi))

    assert in_band(MarkerPanel().color_bgr)
    assert all(in_band(c) for c in MARKER_LIKE_SHIRTS)
    assert not any(in_band(c) for c in SHIRTS)
    w = corridor_world(40, seed=1)
    marker_like = sum(q.shirt_bgr in MARKER_LIKE_SHIRTS for q in w.people)
    assert 1 <= marker_like <= 20


# ---------------------------------------------------------------- contacts


def test_a_robot_driving_into_a_standing_person_is_blamed_once_per_touch() -> None:
    w = box_world([(P1, Pose2(2.0, 3.0, 0.0))])
    q = w.people[0]
    stand(q, 3.6, 3.0)
    for _ in range(60):
        w.command(P1, 0.4, 0.0)
        w.step()
    r = w.robots[P1]
    assert math.hypot(r.pose.x_m - q.x_m, r.pose.y_m - q.y_m) >= r.radius_m + q.radius_m
    assert r.pose.x_m > 2.9 and r.stalled and (q.x_m, q.y_m) == (3.6, 3.0)
    assert w.crowd.contacts_all == 1 and len(w.crowd.blamed) == 1
    assert w.crowd.blamed[0][1:] == (P1, q.pid)
    assert w.robot_robot_collisions == 0 and r.robot_collisions == 0 and r.wall_collisions == 0
    for _ in range(15):  # back off more than 10 cm, then drive in again: a second touch
        w.command(P1, -0.3, 0.0)
        w.step()
    for _ in range(50):
        w.command(P1, 0.4, 0.0)
        w.step()
    assert w.crowd.contacts_all == 2 and len(w.crowd.blamed) == 2
    res = Referee(Config(), w, "box").result()
    assert res.robot_person_contacts == 2 and res.robot_person_contacts_all == 2
    assert res.robot_person_blamed[0] == {"t_s": w.crowd.blamed[0][0], "robot": "pursuer/1", "person": q.pid}
    assert res.robot_robot_collisions == 0 and res.robot_wall_collisions == 0 and res.people == 1


def test_a_person_walking_into_a_standing_robot_is_not_the_robots_fault() -> None:
    """The person stops at the robot (the world does not push it): a contact, not blamed."""
    start = Pose2(5.0, 3.0, 0.5)
    w = box_world([(P1, start)])
    q = w.people[0]
    walk(q, 2.5, 3.0, (8.0, 3.0))
    for _ in range(35):  # 2.5 s to the robot, then 1 s pressing against it
        w.step()
    r = w.robots[P1]
    assert (r.pose.x_m, r.pose.y_m, r.pose.theta_rad) == (start.x_m, start.y_m, start.theta_rad)
    assert q.x_m < 5.0 and math.hypot(r.pose.x_m - q.x_m, r.pose.y_m - q.y_m) >= r.radius_m + q.radius_m
    assert w.crowd.contacts_all == 1 and w.crowd.blamed == []
    res = Referee(Config(), w, "box").result()
    assert res.robot_person_contacts == 0 and res.robot_person_contacts_all == 1


def test_a_robot_is_blocked_by_a_person_as_by_a_robot() -> None:
    """Driving at a person, the robot stops short with zero speed and does not pass through."""
    w = box_world([(P1, Pose2(2.0, 3.0, 0.0))])
    stand(w.people[0], 4.0, 3.0, radius_m=0.3)
    for _ in range(60):
        w.command(P1, 0.75, 0.0)
        w.step()
    r = w.robots[P1]
    assert r.pose.x_m < 4.0 - 0.3 - r.radius_m + 1e-9 and r.v_mps == 0.0


# ---------------------------------------------------------------- no people: the world as before


def test_no_people_leaves_the_world_and_its_random_stream_as_before() -> None:
    """The people draw from their own generator: with robots standing, a world with walkers
    gives the same scans as one without except on the beams that end on a person, and the
    world's generator is in the same state; with people = 0 there are none."""
    robots = [(P1, Pose2(2.0, 3.0, 0.3)), (E0, Pose2(8.0, 3.0, 0.0))]

    def make(n: int) -> World:
        cfg = SimConfig(seed=9, people=n)
        return World(box_room(), robots, cfg, RobotConfig(), np.random.default_rng(9))

    none, some = make(0), make(4)
    assert none.people == [] and len(some.people) == 4
    assert none.rng.bit_generator.state == some.rng.bit_generator.state
    hits = 0
    for _ in range(40):
        none.step()
        some.step()
        a, b = none.scan(P1), some.scan(P1)
        bearings = robots[0][1].theta_rad + a.bearings_rad
        on_person = np.zeros(len(bearings), dtype=bool)
        for q in some.people:
            dx, dy = q.x_m - 2.0, q.y_m - 3.0
            along = dx * np.cos(bearings) + dy * np.sin(bearings)
            on_person |= (along > 0) & (dx * dx + dy * dy - along**2 < q.radius_m**2)
        assert np.array_equal(a.ranges_m[~on_person], b.ranges_m[~on_person])
        assert np.all(b.ranges_m[on_person] <= a.ranges_m[on_person])
        hits += int(on_person.sum())
        assert none.odometry(P1) == some.odometry(P1)
    assert hits > 0
    assert none.rng.bit_generator.state == some.rng.bit_generator.state


# ---------------------------------------------------------------- plumbing and a game


def test_people_flag_config_and_launcher_plumbing() -> None:
    p = build_parser()
    args = p.parse_args(["--sim", "--lockstep", "--people", "7"])
    cfg = _config_from_args(args)
    assert cfg.sim.people == 7
    child = _child_args(args, cfg, "g1")
    assert child[child.index("--people") + 1] == "7"
    assert load_config(None).sim.people == 0
    with pytest.raises(ConfigError, match=str(MAX_SIM_PEOPLE)):
        load_config(None, sim={"people": MAX_SIM_PEOPLE + 1})
    with pytest.raises(ConfigError, match=r"sim\.people"):
        load_config(None, sim={"people": -1})


@pytest.mark.parametrize("value", ["-1", "51"])
def test_people_out_of_range_is_a_parse_error(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--sim", "--lockstep", "--people", value])
    assert e.value.code == 2
    assert "--people must be in 0..50" in capsys.readouterr().err


@pytest.mark.slow  # a few seconds: the fast tier stays under two minutes
def test_a_short_lockstep_game_with_people() -> None:
    """Five walkers in a 15 s lock-step game: it runs, no robot overlaps a person, and the
    result carries the people and their contact counts (and survives its JSON)."""
    cfg = load_config(None, sim={"seed": 2, "people": 5}, game={"max_time_s": 15.0})
    game = LockstepGame(cfg)
    w = game.world
    while game.referee.over is None:
        game.cycle()
        for q in w.people:
            for r in w.robots.values():
                assert math.hypot(r.pose.x_m - q.x_m, r.pose.y_m - q.y_m) >= r.radius_m + q.radius_m - 1e-9
    res = game.referee.result()
    assert res.people == 5 and res.robot_person_contacts == len(res.robot_person_blamed)
    assert res.robot_person_contacts <= res.robot_person_contacts_all
    assert GameResult(**json.loads(res.to_json())) == res
    assert res.detector == "camera" and res.tracking and res.evader_sensing == "laser"  # the defaults
    text = summary(res)
    assert "5 people; camera detector, JPDAF tracker, evader senses by its laser" in text
    blamed = f"({res.robot_person_contacts} the robot's fault)"
    assert f"robot-person {res.robot_person_contacts_all} {blamed}" in text
