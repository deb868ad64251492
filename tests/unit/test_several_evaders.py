"""Several evaders (issue 18): colours told apart, beliefs kept apart, captures one by one,
the assignment of pursuers to evaders, the result's per-evader list."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agent.config import ConfigError, load_config, with_overrides
from agent.coordination import several
from agent.core import evaders
from agent.core.state import Inputs, build_context, initial_state
from agent.core.step import step
from agent.estimation import belief as bel
from agent.estimation.perception.detector import MarkerDetector
from agent.estimation.perception.markers import for_hue
from agent.maps.loader import load_map
from agent.protocol import messages as wire
from agent.protocol.messages import EvaderReport, GameOver, RobotState
from agent.types import CameraModel, Detection, DetectionSet, Odometry, Pose2, RobotId, Role
from sim_agent.run.lockstep import LockstepGame
from sim_agent.world.camera_render import RenderedRobot, render_frame, simulate_scan
from sim_agent.world.camera_sensor import marker_panel
from tests.unit.test_marker_detection import room

P1, P2 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2)
E0, E1 = RobotId(Role.EVADER, 0), RobotId(Role.EVADER, 1)
GRID = load_map("corridor")
TWO = load_config(None, game={"evaders": 2, "tracking": False})  # the latest sighting, no tracker


def odo(t: float, x: float, y: float) -> Odometry:
    return Odometry(t, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, truth=Pose2(x, y, 0.0))


def mass_near(p: np.ndarray, bg: bel.BeliefGrid, x: float, y: float, r: float = 0.8) -> float:
    near = np.hypot(bg.node_x_m - x, bg.node_y_m - y) < r
    return float(p[near].sum())


def test_the_detector_tells_the_two_markers_apart() -> None:
    """A rendered frame with evader/0's yellow marker to the left and evader/1's magenta one to
    the right: each evader's marker config finds its own, at its own bearing, and not the other."""
    cam = CameraModel()
    robot = Pose2(2.0, 5.0, 0.0)
    hues = load_config(None).game.marker_hues
    left = RenderedRobot(Pose2(6.0, 6.0, 0.0), marker=marker_panel(0, hues))
    right = RenderedRobot(Pose2(6.0, 4.0, 0.0), marker=marker_panel(1, hues))
    grid = room()
    rng = np.random.default_rng(0)
    m = cam.mount
    frame = render_frame(grid, robot.compose(Pose2(m.x_m, m.y_m, m.theta_rad)), cam.hfov_rad(0.0),
                         cam.width_px, cam.height_px, [left, right], (), rng, camera_height_m=cam.height_m)
    scan = simulate_scan(grid, robot, [left, right], (), n_beams=361, rng=rng)
    found = {}
    for k in (0, 1):
        ds = MarkerDetector(cam, for_hue(hues[k], 7)).detect(frame.image, 0.0, scan=scan)
        sure = [d for d in ds.detections if d.confidence >= 0.5]
        assert len(sure) == 1, f"evader/{k}: {ds.detections}"
        found[k] = sure[0].bearing_rad
    assert found[0] == pytest.approx(math.atan2(1.0, 4.0), abs=0.05)  # left: positive bearing
    assert found[1] == pytest.approx(-math.atan2(1.0, 4.0), abs=0.05)


def test_a_sighting_of_one_evader_does_not_move_the_other_belief() -> None:
    """A pursuer sees evader/1 3 m ahead: evader/1's estimate and belief go there; evader/0's
    estimate stays empty and its belief there falls (the frame is a miss for evader/0); the
    reports name their evader."""
    s = initial_state(build_context(P1, TWO, GRID, Pose2(2.0, 7.0, 0.0)))
    assert len(s.hunts) == 1
    bg = s.world.cells
    before0 = mass_near(s.belief.p, bg, 5.0, 7.0)
    det = DetectionSet(0.1, (Detection(0.0, 3.0, evader=1),))
    s, out = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), detections=(det,)), 0.1)
    reports = {r.evader: r for r in out.publish if isinstance(r, EvaderReport)}
    assert set(reports) == {0, 1}
    assert reports[0].position is None and reports[1].position == pytest.approx((5.0, 7.0))
    s, _ = step(s, Inputs(odometry=(odo(0.2, 2.0, 7.0),)), 0.2)  # own frames fold a tick late
    assert s.evader.position is None
    assert evaders.estimate(s, 1).position == pytest.approx((5.0, 7.0))
    hunt = s.hunts[0].belief
    assert hunt is not None and mass_near(hunt.p, bg, 5.0, 7.0) > 0.5
    assert mass_near(s.belief.p, bg, 5.0, 7.0) < before0


def test_a_teammate_report_of_one_evader_moves_only_its_belief() -> None:
    """A teammate's report of evader/1 goes into evader/1's estimate, not evader/0's."""
    s = initial_state(build_context(P1, TWO, GRID, Pose2(2.0, 7.0, 0.0)))
    rep = EvaderReport(P2, 0.1, Pose2(8.0, 7.0, 0.0), (10.0, 7.0), (0.01, 0.0, 0.0, 0.01), evader=1)
    s, _ = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), messages=(rep,)), 0.1)
    assert s.evader.position is None
    assert evaders.estimate(s, 1).position == pytest.approx((10.0, 7.0))
    assert s.phase == "pursue" and s.assignment is not None and s.assignment.hunting[P1] == 1


def test_a_captured_evader_leaves_and_its_pursuers_are_reassigned() -> None:
    """Two pursuers hunt evader/0 and evader/1 one each; evader/1's capture is announced: the
    game goes on, evader/1 is out, and both pursuers now hunt evader/0. The last capture ends
    the game."""
    s = initial_state(build_context(P1, TWO, GRID, Pose2(2.0, 7.0, 0.0)))
    mate = RobotState(P2, 0.1, Pose2(14.0, 7.0, 0.0), 0.0, 0.0, "search")
    r0 = EvaderReport(P2, 0.1, Pose2(14.0, 7.0, 0.0), (4.0, 7.0), (0.01, 0.0, 0.0, 0.01), evader=0)
    r1 = EvaderReport(P2, 0.1, Pose2(14.0, 7.0, 0.0), (16.0, 7.0), (0.01, 0.0, 0.0, 0.01), evader=1)
    s, _ = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), messages=(mate, r0, r1)), 0.1)
    assert s.assignment is not None and s.assignment.hunting == {P1: 0, P2: 1}
    caught = GameOver(P2, 0.2, "capture", P2, 0.6, evader=1)
    mate = RobotState(P2, 0.2, Pose2(15.5, 7.0, 0.0), 0.0, 0.0, "pursue")
    r0 = EvaderReport(P2, 0.2, Pose2(15.5, 7.0, 0.0), (4.0, 7.0), (0.01, 0.0, 0.0, 0.01), evader=0)
    s, out = step(s, Inputs(odometry=(odo(0.2, 2.0, 7.0),), messages=(mate, r0, caught)), 0.2)
    assert s.captured == {1} and s.game_over is None and out.command != (0.0, 0.0)
    assert s.assignment is not None and s.assignment.hunting == {P1: 0, P2: 0}
    assert not [m for m in out.publish if isinstance(m, EvaderReport) and m.evader == 1]  # out of the game
    last = GameOver(P2, 0.3, "capture", P2, 0.6, evader=0)
    mate = RobotState(P2, 0.3, Pose2(4.6, 7.0, 0.0), 0.0, 0.0, "pursue")  # where it claims it is
    s, out = step(s, Inputs(odometry=(odo(0.3, 2.0, 7.0),), messages=(mate, last)), 0.3)
    assert s.game_over == last and out.command == (0.0, 0.0)


def test_the_captured_evader_itself_stops_the_other_plays_on() -> None:
    """Evader/1 hears its own capture and stops; evader/0 hearing it plays on."""
    caught = GameOver(P1, 0.2, "capture", P1, 0.6, evader=1)
    for me, stops in ((E1, True), (E0, False)):
        s = initial_state(build_context(me, TWO, GRID, Pose2(12.0, 7.0, 0.0)))
        s, _ = step(s, Inputs(odometry=(odo(0.1, 12.0, 7.0),)), 0.1)
        s, _ = step(s, Inputs(odometry=(odo(0.2, 12.0, 7.0),), messages=(caught,)), 0.2)
        assert (s.game_over is not None) is stops and s.captured == {1}


def test_the_evader_announces_its_own_capture_by_number() -> None:
    s = initial_state(build_context(E1, TWO, GRID, Pose2(10.0, 7.0, 0.0)))
    near = RobotState(P2, 0.1, Pose2(10.5, 7.0, math.pi), 0.3, 0.0, "pursue")
    _, out = step(s, Inputs(odometry=(odo(0.1, 10.0, 7.0),), messages=(near,)), 0.1)
    over = [m for m in out.publish if isinstance(m, GameOver)]
    assert over and over[0].captured_by == P2 and over[0].evader == 1


def test_hungarian_assignment_on_travel_time_with_hysteresis() -> None:
    """Each evader gets its nearest pursuer; an almost-tied swap does not flap (the bonus for
    the previous pairs); with every evader tracked the spare pursuer joins its nearest."""
    ids = [P1, P2]
    travel = np.array([[10.0, 20.0], [20.0, 10.0]])
    assert several.assign(travel, ids, [0, 1], {}, fill=False) == {P1: 0, P2: 1}
    tied = np.array([[10.0, 11.0], [11.0, 10.0]])
    assert several.assign(tied, ids, [0, 1], {P1: 1, P2: 0}, fill=False) == {P1: 1, P2: 0}
    three = [P1, P2, RobotId(Role.PURSUER, 3)]
    spare = np.array([[10.0, 20.0], [20.0, 10.0], [30.0, 12.0]])
    assert several.assign(spare, three, [0, 1], {}, fill=False) == {P1: 0, P2: 1}
    assert several.assign(spare, three, [0, 1], {}, fill=True)[three[2]] == 1


def test_unassigned_pursuers_search_the_union_of_the_unseen() -> None:
    """Three pursuers, evader/0 tracked and evader/1 not: one pursuer hunts evader/0, the other
    two search evader/1's belief (not evader/0's)."""
    cfg = TWO.game
    bg = initial_state(build_context(P1, TWO, GRID, Pose2(2.0, 7.0, 0.0))).world.cells
    p0 = np.zeros(bg.n_nodes)
    p0[bg.node_at(4.0, 7.0)] = 1.0
    p1 = np.zeros(bg.n_nodes)
    p1[bg.node_at(20.0, 7.0)] = 1.0
    P3 = RobotId(Role.PURSUER, 3)
    team = {P1: (2.0, 7.0), P2: (3.0, 7.0), P3: (12.0, 7.0)}
    a = several.decide(cfg, bg, {0: p0, 1: p1}, team, P1, {0: (0.0, 0.0)})
    assert set(a.hunting) == {P2} or set(a.hunting) == {P1}
    searchers = [r for r in team if r not in a.hunting]
    assert a.search is not None and set(a.search.targets) == set(searchers)
    assert all(math.dist(a.decision.targets[r], (20.0, 7.0)) < 1.5 for r in searchers)


def test_union_is_the_probability_that_some_evader_is_there() -> None:
    u = several.union([np.array([0.5, 0.0, 0.5]), np.array([0.5, 0.5, 0.0])])
    assert u == pytest.approx([0.75, 0.5, 0.5])


def test_protocol_names_the_evader_and_defaults_to_evader_0() -> None:
    rep = EvaderReport(P1, 1.0, Pose2(1.0, 2.0, 0.0), (3.0, 4.0), evader=2)
    over = GameOver(P1, 1.0, "capture", P1, 0.5, evader=1)
    for m in (rep, over):
        assert wire.decode(wire.encode(m, "g"), "g") == m
    import msgpack

    raw = msgpack.unpackb(wire.encode(GameOver(P1, 1.0, "capture", P1, 0.5), "g"))
    del raw["evader"]  # a sender from before the field
    assert wire.decode(msgpack.packb(raw), "g").evader == 0  # type: ignore[union-attr]
    raw["evader"] = -1
    with pytest.raises(wire.MessageError, match="evader"):
        wire.decode(msgpack.packb(raw), "g")


def test_config_checks_the_evaders_and_their_hues() -> None:
    with pytest.raises(ConfigError, match="evaders"):
        load_config(None, game={"evaders": 5})
    with pytest.raises(ConfigError, match="marker_hues"):
        load_config(None, game={"evaders": 2, "marker_hues": [27, 30]})
    assert with_overrides(load_config(None), "game", evaders=3).game.evaders == 3


def test_one_evader_result_is_unchanged_apart_from_the_evaders_list() -> None:
    """A game with one evader: the result's fields are the ones it always had, plus ``evaders``
    with that one evader's capture (the same as the game's)."""
    cfg = load_config(None, sim={"seed": 1, "detector": "oracle"},
                      game={"max_time_s": 60.0, "tracking": False})
    r = LockstepGame(cfg).run()
    d = json.loads(r.to_json())
    assert d["evaders"] == [
        {"id": "evader/0", "captured": r.captured, "capture_time_s": r.capture_time_s,
         "captured_by": r.captured_by}
    ]
    assert r.captured and r.reason == "capture"
    before = {  # the result's fields before issue 18
        "captured", "capture_time_s", "captured_by", "announced_by", "reason", "sim_time_s",
        "true_distance_m", "robot_wall_collisions", "robot_robot_collisions", "robot_robot_contacts",
        "min_pursuer_separation_m", "path_length_m", "seed", "map", "pursuers", "prior_map",
        "explored_fraction", "explored_fraction_at", "explore_time_s", "people", "robot_person_contacts",
        "robot_person_contacts_all", "robot_person_blamed", "detector", "tracking", "evader_sensing",
        "unknown_starts", "merge_time_s", "merge_error_m", "merge_error_deg", "false_captures",
        "version", "extra",
    }
    assert set(d) == before | {"evaders"}


@pytest.mark.slow
def test_two_evaders_lockstep_game_captures_both_one_by_one() -> None:
    """Two evaders, two pursuers (oracle detector, ground truth): the first capture takes its
    evader out of the world (parked, marker down), the game ends with the second."""
    cfg = load_config(None, sim={"seed": 0, "detector": "oracle"}, game={"evaders": 2, "max_time_s": 200.0})
    g = LockstepGame(cfg)
    r = g.run()
    assert [e["id"] for e in r.evaders] == ["evader/0", "evader/1"]
    assert r.captured and all(e["captured"] for e in r.evaders)
    assert r.capture_time_s == max(e["capture_time_s"] for e in r.evaders)
    first = min(r.evaders, key=lambda e: e["capture_time_s"])
    assert RobotId.parse(first["id"]) in g.world.left
    assert r.robot_robot_collisions == 0 and not r.false_captures


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_multiprocess_game_with_two_evaders(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`pe-agent --sim --evaders 2`: the world and an agent process per evader over Zenoh; the
    first capture takes its evader out, the game ends (exit code 0) when both are captured."""
    import os
    import subprocess
    import sys

    out = tmp_path / "result.json"
    proc = subprocess.run(
        [sys.executable, "-m", "agent.cli", "--sim", "--evaders", "2", "--seed", "0", "--detector", "oracle",
         "--localization", "truth", "--speed", "2", "--max-time", "200", "--result-json", str(out)],
        env={**os.environ, "PYTHONUNBUFFERED": "1"}, capture_output=True, text=True, timeout=280,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["captured"] and [e["captured"] for e in r["evaders"]] == [True, True]
    assert r["capture_time_s"] == max(e["capture_time_s"] for e in r["evaders"])
    assert "giving up" not in proc.stderr  # the captured evader heard its end and stopped


def test_a_captured_evader_seen_again_is_back_in_the_game() -> None:
    """A capture judged on an estimate can be false: three sure sightings of that evader's
    marker after the announcement (a truly captured evader takes it down) put it back."""
    s = initial_state(build_context(P1, TWO, GRID, Pose2(2.0, 7.0, 0.0)))
    mate = RobotState(P2, 0.1, Pose2(14.0, 7.0, 0.0), 0.0, 0.0, "search")
    caught = GameOver(P2, 0.1, "capture", P2, 0.7, evader=1)
    s, _ = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), messages=(mate, caught)), 0.1)
    assert s.captured == {1}
    early = DetectionSet(0.2, (Detection(0.0, 3.0, evader=1),))  # in flight at the capture: ignored
    s, _ = step(s, Inputs(odometry=(odo(0.2, 2.0, 7.0),), detections=(early,)), 0.2)
    assert s.captured == {1} and s.seen_after == {1: 0}
    for k, t in enumerate((3.0, 3.2, 3.4)):
        det = DetectionSet(t, (Detection(0.0, 3.0, evader=1),))
        s, out = step(s, Inputs(odometry=(odo(t, 2.0, 7.0),), detections=(det,)), t)
        assert s.captured == (set() if k == 2 else {1})
    assert any("back in the game" in line for _, line in out.log)
