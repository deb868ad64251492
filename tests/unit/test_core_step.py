"""The agent core: purity, capture criterion, game over, peer loss, team decisions, belief."""

from __future__ import annotations

import copy
import math

import pytest

from agent.config import load_config, with_overrides
from agent.coordination.policies import CAPTURE_AIM
from agent.core.state import Inputs, build_context, initial_state
from agent.core.step import step
from agent.maps.loader import load_map
from agent.protocol.messages import EvaderReport, GameOver, RobotState
from agent.types import Detection, DetectionSet, Odometry, Pose2, RobotId, Role
from agent.viz.events import VizGrid, VizPoints
from tests.worlds import disc_ahead

P1, P2, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)
CFG = load_config(None)
GRID = load_map("corridor")


def odo(t: float, x: float, y: float, th: float = 0.0) -> Odometry:
    return Odometry(t, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, truth=Pose2(x, y, th))


SIGHTING = with_overrides(CFG, "game", tracking=False)  # the latest sighting, no tracker


def state_for(me: RobotId, x: float = 2.0, y: float = 7.0, cfg=CFG):  # type: ignore[no-untyped-def]
    return initial_state(build_context(me, cfg, GRID, Pose2(x, y, 0.0)))


def test_step_does_not_modify_its_input_state() -> None:
    """step() returns a new state and leaves the one it was given untouched."""
    s0 = state_for(P1)
    s1, _ = step(s0, Inputs(odometry=(odo(0.1, 2.0, 7.0),)), 0.1)
    before = copy.copy(s1)
    s2, _ = step(s1, Inputs(odometry=(odo(0.2, 2.1, 7.0),)), 0.2)
    assert s0.pose is None and s0.tick == 0
    assert s1.tick == before.tick and s1.pose == before.pose and s1.nav.path == before.nav.path
    assert s2.tick == 2 and s2.pose == Pose2(2.1, 7.0, 0.0)


def test_same_inputs_same_outputs() -> None:
    """The core is deterministic: the same inputs give identical outputs."""
    inputs = Inputs(odometry=(odo(0.1, 2.0, 7.0),))
    _, a = step(state_for(P1), inputs, 0.1)
    _, b = step(state_for(P1), inputs, 0.1)
    assert a == b


def test_pursuer_announces_capture_within_r_s() -> None:
    """Without the tracker, a pursuer that sees the evader 0.7 m ahead (r_s = 0.8 m) announces
    capture at once and stops."""
    cfg = with_overrides(CFG, "game", tracking=False)
    s = initial_state(build_context(P1, cfg, GRID, Pose2(2.0, 7.0, 0.0)))
    det = DetectionSet(0.1, (Detection(0.0, 0.7),))
    s, out = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), detections=(det,)), 0.1)
    over = [m for m in out.publish if isinstance(m, GameOver)]
    assert over and over[0].captured_by == P1 and over[0].distance_m == pytest.approx(0.7)
    assert out.command == (0.0, 0.0) and s.phase == "stopped"


def test_pursuer_announces_capture_on_the_tracked_evader() -> None:
    """With the tracker (the default), a marker sighting alone is not yet the evader: the body
    the laser sees 0.7 m ahead is confirmed over a few scans, the marker makes it the evader,
    and the pursuer announces capture on that track within a second."""
    s = state_for(P1)
    announced = None
    drawn: list[VizPoints] = []
    for k in range(1, 8):
        t = round(0.2 * k, 3)
        det = DetectionSet(t, (Detection(0.0, 0.7),))
        s, out = step(s, Inputs((odo(t, 2.0, 7.0),), (disc_ahead(t, 0.7),), detections=(det,)), t)
        drawn += [v for v in out.viz if isinstance(v, VizPoints) and v.path.endswith("tracks/evader")]
        over = [m for m in out.publish if isinstance(m, GameOver)]
        if over:
            announced = (t, over[0])
            break
        assert k > 1 or s.game_over is None  # one frame is not enough
    assert announced is not None and announced[0] <= 1.0
    assert announced[1].captured_by == P1 and announced[1].distance_m == pytest.approx(0.7, abs=0.1)
    assert any(v.positions and math.dist(v.positions[0], (2.7, 7.0)) < 0.1 for v in drawn)  # shown


def test_no_capture_beyond_r_s_and_pursuit_starts() -> None:
    """Without the tracker, at 3 m the pursuer reports the evader to the team and pursues, from
    the next tick on (its own frames enter the belief together with its teammates')."""
    s = state_for(P1, cfg=SIGHTING)
    det = DetectionSet(0.1, (Detection(0.0, 3.0),))
    s, out = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), detections=(det,)), 0.1)
    assert not [m for m in out.publish if isinstance(m, GameOver)]
    reports = [m for m in out.publish if isinstance(m, EvaderReport)]
    assert reports and reports[0].position == pytest.approx((5.0, 7.0))
    s, out = step(s, Inputs(odometry=(odo(0.2, 2.0, 7.0),)), 0.2)
    assert s.phase == "pursue"
    assert s.decision is not None and s.decision.evader == pytest.approx((5.0, 7.0), abs=0.15)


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
    over = GameOver(P1, 0.2, "capture", P1, 0.7)
    s, out = step(s, Inputs(odometry=(odo(0.2, 2.0, 7.0),), messages=(over,)), 0.2)
    assert out.command == (0.0, 0.0) and s.game_over is not None


def test_team_sighting_starts_pursuit() -> None:
    """An evader report from a teammate switches this pursuer to pursuit: improved-global-max
    sends it to its point of the circle C around the reported position (eq. 10)."""
    s = state_for(P2)
    rep = EvaderReport(P1, 0.1, Pose2(5.0, 7.0, 0.0), (8.0, 7.0))
    s, _ = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),), messages=(rep,)), 0.1)
    r = CAPTURE_AIM * CFG.game.capture_radius_m
    assert s.phase == "pursue" and s.nav.goal is not None
    assert s.nav.goal == pytest.approx((8.0 - r, 7.0), abs=0.15)


def test_pursuers_agree_on_distinct_search_targets_and_drop_a_lost_peer() -> None:
    """Two pursuers hearing each other compute the same team decision, with distinct search
    targets, each taking its own; when one is lost the other decides for itself alone."""
    a, b = state_for(P1, 2.0, 6.5), state_for(P2, 2.0, 7.5)
    a, out_a = step(a, Inputs(odometry=(odo(0.1, 2.0, 6.5),)), 0.1)
    b, out_b = step(b, Inputs(odometry=(odo(0.1, 2.0, 7.5),)), 0.1)
    state_a = [m for m in out_a.publish if isinstance(m, RobotState)]
    state_b = [m for m in out_b.publish if isinstance(m, RobotState)]
    a, _ = step(a, Inputs(odometry=(odo(2.0, 2.0, 6.5),), messages=tuple(state_b)), 2.0)
    b, _ = step(b, Inputs(odometry=(odo(2.0, 2.0, 7.5),), messages=tuple(state_a)), 2.0)
    assert a.decision is not None and b.decision is not None
    assert a.decision.targets == b.decision.targets and set(a.decision.targets) == {P1, P2}
    assert a.decision.targets[P1] != a.decision.targets[P2]
    assert a.nav.goal == a.decision.targets[P1] and b.nav.goal == b.decision.targets[P2]
    b, out = step(b, Inputs(odometry=(odo(2.1, 2.0, 7.5),), peers_lost=(P1,)), 2.1)
    assert P1 in b.peers.lost and P1 not in b.peers.states
    assert b.decision is not None and set(b.decision.targets) == {P2}
    assert any("lost" in text for _, text in out.log)


def test_commands_respect_the_robot_limits() -> None:
    """Whatever the core decides, the command is within the Pioneer's limits."""
    s = state_for(P1)
    for k in range(1, 40):
        s, out = step(s, Inputs(odometry=(odo(0.1 * k, 2.0, 7.0, 0.3 * k),)), 0.1 * k)
        v, w = out.command
        assert abs(v) <= CFG.robot.max_v_mps and abs(w) <= CFG.robot.max_w_radps + 1e-12


def test_pursuer_draws_its_belief_role_and_targets() -> None:
    """The visual items include the belief map as a grid image, the role and the targets."""
    s = state_for(P1)
    s, out = step(s, Inputs(odometry=(odo(0.1, 2.0, 7.0),)), 0.1)
    grids = [v for v in out.viz if isinstance(v, VizGrid)]
    assert grids and len(grids[0].pixels) == grids[0].width * grids[0].height
    assert grids[0].resolution_m == pytest.approx(0.4) and max(grids[0].pixels) == 255
    paths = {v.path for v in out.viz}
    assert {"world/agents/pursuer1/role", "world/agents/pursuer1/targets"} <= paths


def _mass_near(s, x: float, y: float, radius_m: float) -> float:  # type: ignore[no-untyped-def]
    cells = s.world.cells
    near = (cells.node_x_m - x) ** 2 + (cells.node_y_m - y) ** 2 < radius_m**2
    return float(s.belief.p[near].sum())


@pytest.mark.parametrize("range_m", [None, 3.0])
def test_a_confident_sighting_without_laser_range_never_clears_the_belief(range_m: float | None) -> None:
    """The robot-mode bug: a marker the camera sees but the laser gives no range for (every
    sighting on a robot whose camera driver had no scan) was a *negative* observation that
    cleared the footprint where the evader stood. It is a bearing-only detection: mass along
    the bearing grows, and the report tells the team the bearing, not a miss."""
    start = state_for(P1, cfg=SIGHTING)
    ahead = _mass_near(start, 5.0, 7.0, 0.6)  # the evader 3 m ahead, inside the camera's view
    det = DetectionSet(0.1, (Detection(0.0, range_m, confidence=0.9),))
    s, out = step(start, Inputs(odometry=(odo(0.1, 2.0, 7.0),), detections=(det,)), 0.1)
    (report,) = [m for m in out.publish if isinstance(m, EvaderReport)]
    s, _ = step(s, Inputs(odometry=(odo(0.2, 2.0, 7.0),)), 0.2)  # own frames fold a tick late
    assert _mass_near(s, 5.0, 7.0, 0.6) > 5.0 * ahead
    miss, _ = step(start, Inputs(odometry=(odo(0.1, 2.0, 7.0),), detections=(DetectionSet(0.1, ()),)), 0.1)
    miss, _ = step(miss, Inputs(odometry=(odo(0.2, 2.0, 7.0),)), 0.2)
    assert _mass_near(miss, 5.0, 7.0, 0.6) < 0.5 * ahead  # a real miss does clear it
    if range_m is None:
        assert report.position is None and report.bearing_rad == pytest.approx(0.0)
        # no range: the mass spreads along the ray, not onto one point
        assert _mass_near(s, 7.0, 7.0, 0.6) > 5.0 * _mass_near(start, 7.0, 7.0, 0.6)
        assert _mass_near(s, 3.5, 8.5, 0.6) < 0.1 * _mass_near(start, 3.5, 8.5, 0.6)  # off the bearing
    else:
        assert report.position == pytest.approx((5.0, 7.0)) and report.bearing_rad is None
