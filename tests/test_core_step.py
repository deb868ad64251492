"""The agent core: purity, capture criterion, game over, peer loss, search split."""

from __future__ import annotations

import copy
import math

import pytest

from agent.config import load_config
from agent.coordination.messages import EvaderReport, GameOver, RobotState
from agent.core.step import Inputs, build_context, initial_state, step
from agent.core.types import Detection, DetectionSet, Odometry, Pose2, Role, RobotId
from agent.maps.loader import load_map

P1, P2, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)
CFG = load_config(None)
GRID = load_map("corridor")


def odo(t: float, x: float, y: float, th: float = 0.0) -> Odometry:
    return Odometry(t, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, truth=Pose2(x, y, th))


def state_for(me: RobotId, x: float = 2.0, y: float = 7.0):  # type: ignore[no-untyped-def]
    return initial_state(build_context(me, CFG, GRID, Pose2(x, y, 0.0)))


def test_step_does_not_modify_its_input_state() -> None:
    """step() returns a new state and leaves the one it was given untouched."""
    s0 = state_for(P1)
    s1, _ = step(s0, Inputs(odometry=(odo(0.1, 2.0, 7.0),)), 0.1)
    before = copy.copy(s1)
    s2, _ = step(s1, Inputs(odometry=(odo(0.2, 2.1, 7.0),)), 0.2)
    assert s0.pose is None and s0.tick == 0
    assert s1.tick == before.tick and s1.pose == before.pose and s1.path == before.path
    assert s2.tick == 2 and s2.pose == Pose2(2.1, 7.0, 0.0)


def test_same_inputs_same_outputs() -> None:
    """The core is deterministic: the same inputs give identical outputs."""
    inputs = Inputs(odometry=(odo(0.1, 2.0, 7.0),))
    _, a = step(state_for(P1), inputs, 0.1)
    _, b = step(state_for(P1), inputs, 0.1)
    assert a == b


def test_pursuer_announces_capture_within_r_s() -> None:
    """A pursuer that sees the evader 0.7 m ahead (r_s = 0.8 m) announces capture and stops."""
    s = state_for(P1)
    det = DetectionSet(0.1, (Detection(0.0, 0.7),))
    s, out = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), detections=(det,)), 0.1)
    over = [m for m in out.publish if isinstance(m, GameOver)]
    assert over and over[0].captured_by == P1 and over[0].distance_m == pytest.approx(0.7)
    assert out.command == (0.0, 0.0) and s.phase == "stopped"


def test_no_capture_beyond_r_s_and_pursuit_starts() -> None:
    """At 3 m the pursuer reports the evader to the team and pursues instead."""
    s = state_for(P1)
    det = DetectionSet(0.1, (Detection(0.0, 3.0),))
    s, out = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), detections=(det,)), 0.1)
    assert not [m for m in out.publish if isinstance(m, GameOver)]
    reports = [m for m in out.publish if isinstance(m, EvaderReport)]
    assert reports and reports[0].position == pytest.approx((5.0, 7.0))
    assert s.phase == "pursue"


def test_evader_announces_capture_from_pursuer_states() -> None:
    """The evader measures d <= r_s from a pursuer's shared pose and announces it."""
    s = state_for(E0, 10.0, 7.0)
    near = RobotState(P2, 0.1, Pose2(10.5, 7.0, math.pi), 0.3, 0.0, "pursue")
    s, out = step(s, Inputs(odometry=(odo(0.1, 10.0, 7.0),), messages=(near,)), 0.1)
    over = [m for m in out.publish if isinstance(m, GameOver)]
    assert over and over[0].captured_by == P2


def test_game_over_from_anyone_stops_the_robot() -> None:
    """A game-over message from a teammate makes this robot stop where it is."""
    s = state_for(P2)
    s, out = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),)), 0.1)
    s, out = step(s, Inputs(odometry=(odo(0.2, 2.0, 7.0),), messages=(GameOver(P1, 0.2, "capture", P1, 0.7),)), 0.2)
    assert out.command == (0.0, 0.0) and s.game_over is not None


def test_team_sighting_starts_pursuit() -> None:
    """An evader report from a teammate switches this pursuer to pursuit of that position."""
    s = state_for(P2)
    rep = EvaderReport(P1, 0.1, Pose2(5.0, 7.0, 0.0), (8.0, 7.0))
    s, _ = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), messages=(rep,)), 0.1)
    assert s.phase == "pursue" and s.goal is not None and s.goal[0] == pytest.approx(8.0 - 0.4, abs=0.01)


def test_search_is_split_and_a_lost_peer_hands_over_its_share() -> None:
    """With two pursuers each takes half of the sweep; when one is lost the other takes all."""
    s = state_for(P1)
    peer = RobotState(P2, 0.1, Pose2(2.0, 7.5, 0.0), 0.0, 0.0, "search")
    s, _ = step(s, Inputs(odometry=(odo(0.1, 2.0, 6.5),), messages=(peer,)), 0.1)
    n = len(s.ctx.search.waypoints)
    assert s.waypoint is not None and s.waypoint < math.ceil(n / 2)
    s2 = state_for(P2)
    s2, _ = step(s2, Inputs(odometry=(odo(0.1, 2.0, 7.5),), messages=(RobotState(P1, 0.1, Pose2(2.0, 6.5, 0.0), 0.0, 0.0, "search"),)), 0.1)
    assert s2.waypoint is not None and s2.waypoint >= n // 2
    s2, out = step(s2, Inputs(odometry=(odo(0.2, 2.0, 7.5),), peers_lost=(P1,)), 0.2)
    assert P1 in s2.lost and P1 not in s2.peers
    assert s2.waypoint == 0
    assert any("lost" in text for _, text in out.log)


def test_commands_respect_the_robot_limits() -> None:
    """Whatever the core decides, the command is within the Pioneer's limits."""
    s = state_for(P1)
    for k in range(1, 40):
        s, out = step(s, Inputs(odometry=(odo(0.1 * k, 2.0, 7.0, 0.3 * k),)), 0.1 * k)
        v, w = out.command
        assert abs(v) <= CFG.robot.max_v_mps and abs(w) <= CFG.robot.max_w_radps + 1e-12
