"""A robot that cannot make progress re-plans round what blocks it (issue 17).

The detector (:mod:`agent.navigation.progress`) on hand-made ticks, and the navigation closed
round a small unicycle world with a stopped body that is not on the map: without the
detector the robot stays in front of the body for good; with it the robot goes round.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.config import RobotConfig, load_config
from agent.maps.grid import OCCUPIED, OccupancyGrid
from agent.maps.planning import build_planning_grid
from agent.navigation import move, progress, safety
from agent.navigation.clearance import surroundings
from agent.navigation.limit_cycle import Avoidance
from agent.navigation.move import NavConfig, Navigator, NavState
from agent.navigation.progress import Block, Progress, ProgressConfig
from agent.types import LaserScan, Point, Pose2, RobotId, Role

P1, P2 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2)
E0 = RobotId(Role.EVADER, 0)
ROBOT = RobotConfig()
R = ROBOT.radius_m
PC = ProgressConfig()


def room(w_m: float = 12.0, h_m: float = 6.0) -> OccupancyGrid:
    """A walled w x h m room (0.05 m cells, origin at 0)."""
    res = 0.05
    data = np.zeros((round(h_m / res), round(w_m / res)), dtype=np.int8)
    data[[0, -1], :] = OCCUPIED
    data[:, [0, -1]] = OCCUPIED
    return OccupancyGrid(data, res, 0.0, 0.0)


PLANNER = build_planning_grid(room(), R, 0.12, 0.2, seeds=[(2.0, 3.0)])


def scan_of_disc(pose: Pose2, centre: Point, radius_m: float) -> LaserScan:
    """A 181-beam 180° scan from ``pose`` that sees one disc (world frame) and nothing else."""
    b = np.linspace(-math.pi / 2, math.pi / 2, 181)
    dx, dy = centre[0] - pose.x_m, centre[1] - pose.y_m
    c, s = math.cos(pose.theta_rad), math.sin(pose.theta_rad)
    along_c, perp_c = c * dx + s * dy, -s * dx + c * dy  # the centre in the robot frame
    # ray t*(cos b, sin b) meets the circle: t^2 - 2 t (u.p) + |p|^2 - r^2 = 0
    up = along_c * np.cos(b) + perp_c * np.sin(b)
    disc = up * up - (along_c**2 + perp_c**2 - radius_m**2)
    t = up - np.sqrt(np.maximum(disc, 0.0))
    hit = (disc > 0.0) & (t > 0.0)
    r = np.where(hit, t, 8.0)
    return LaserScan(0.0, -math.pi / 2, math.pi / 180, r, 8.0, np.where(hit, 0, 1).astype(np.uint8))


def drive(cfg: NavConfig, body: Point, goal: Point, ticks: int = 450) -> tuple[list[Point], NavState]:
    """Pursuer 2 from (2, 3) facing +x toward ``goal`` with :func:`move.go` at 0.5 m/s; the
    command passes the safety gate on the laser's front clearance, and the body (a stopped
    robot, not on the map) cannot be driven into. Returns the true track and the last state."""
    n = Navigator(P2, PLANNER, ROBOT, cfg)
    pose, nav = Pose2(2.0, 3.0, 0.0), NavState()
    track = [(pose.x_m, pose.y_m)]
    for k in range(ticks):
        now = 0.1 * k
        around = surroundings(scan_of_disc(pose, body, R), pose, PLANNER, R, cfg, watch_unmapped=False)
        nav, (v, w) = move.go(nav, n, pose, around, goal, now, 0.5, 2.0, ())
        v, w = safety.gate(v, w, pose=pose, me=P2, peers=[], front_clearance_m=around.front_clearance_m,
                           limits=ROBOT, faults=False)
        th = pose.theta_rad + 0.1 * w
        nxt = Pose2(pose.x_m + 0.1 * v * math.cos(th), pose.y_m + 0.1 * v * math.sin(th), th)
        if math.hypot(nxt.x_m - body[0], nxt.y_m - body[1]) < 2.0 * R:
            nxt = Pose2(pose.x_m, pose.y_m, th)  # bodies do not pass through each other
        pose = nxt
        track.append((pose.x_m, pose.y_m))
        if math.dist(track[-1], goal) < 0.3:
            break
    return track, nav


def test_a_stopped_body_on_the_way_is_planned_round() -> None:
    goal, body = (10.0, 3.0), (3.2, 3.0)
    off = dataclasses.replace(NavConfig(), progress=dataclasses.replace(PC, enabled=False))
    track, _ = drive(off, body, goal)
    assert math.dist(track[-1], goal) > 6.0  # before issue 17: in front of the body for good
    track, nav = drive(NavConfig(), body, goal)
    assert math.dist(track[-1], goal) < 0.3
    assert nav.progress.stuck >= 1
    # it got round within a few seconds of stopping: past the body well before 20 s
    past = next(k for k, p in enumerate(track) if p[0] > body[0] + 0.5)
    assert past * 0.1 < 20.0
    assert min(math.dist(p, body) for p in track) >= 2.0 * R - 1e-9


def test_progress_restarts_the_window() -> None:
    block = Block(((3.0, 3.0, 0.6),), math.inf)
    p = Progress()
    for k in range(60):  # 6 s, 0.1 m per tick: always progressing
        pose = Pose2(1.0 + 0.1 * k, 3.0, 0.0)
        v = progress.watch(p, pose, (10.0, 3.0), 0.1 * k, True, block, True, 0.4, PC)
        assert not v.stuck
        p = v.progress


def stall(p: Progress, seconds: float, block: Block | None, can_back: bool = True, front_m: float = 0.4,
          wants: bool = True, t0: float = 0.0) -> tuple[Progress, list[float], list[float]]:
    """Stand still at (2, 3) for ``seconds``: the times it got stuck and the times it backed."""
    stuck, backing = [], []
    pose = Pose2(2.0, 3.0, 0.0)
    for k in range(round(seconds / 0.1)):
        now = t0 + 0.1 * k
        v = progress.watch(p, pose, (10.0, 3.0), now, wants, block, can_back, front_m, PC)
        p = v.progress
        if v.stuck:
            stuck.append(now)
        if v.backing:
            backing.append(now)
    return p, stuck, backing


def test_a_stall_in_front_of_a_body_is_stuck_after_the_window() -> None:
    block = Block(((2.6, 3.0, 0.64),), math.inf)
    p, stuck, backing = stall(Progress(), 4.0, block)
    assert stuck and abs(stuck[0] - PC.window_s) < 0.15
    assert len(p.blocks) == 1 and p.blocks[0].until_s == pytest.approx(stuck[0] + PC.overlay_s)
    # pressed against it (0.4 m < backoff_clear_m): it backs off for backoff_s after getting stuck
    assert backing and backing[0] == stuck[0]
    assert backing[-1] - stuck[0] == pytest.approx(PC.backoff_s - 0.1, abs=0.11)


def test_no_back_off_without_room_and_nothing_done_without_a_blocker() -> None:
    block = Block(((2.6, 3.0, 0.64),), math.inf)
    _, stuck, backing = stall(Progress(), 4.0, block, can_back=False)
    assert stuck and not backing
    _, stuck, backing = stall(Progress(), 4.0, block, front_m=1.0)
    assert stuck and not backing  # the return is not near enough to need room first
    p, stuck, _ = stall(Progress(), 8.0, None)  # waiting for the gate, or turning: nothing blocks
    assert not stuck and not p.blocks
    p, stuck, _ = stall(Progress(), 8.0, block, wants=False)  # at its goal, or giving way
    assert not stuck


def test_the_overlay_lapses_and_is_bounded() -> None:
    block = Block(((2.6, 3.0, 0.64),), math.inf)
    p, stuck, _ = stall(Progress(), 30.0, block)
    assert len(stuck) >= PC.max_blocks + 1
    assert len(p.blocks) <= PC.max_blocks
    assert progress.active(p, stuck[-1] + PC.overlay_s + 0.1) == ()


def test_blocker_is_a_body_behind_the_return() -> None:
    pose = Pose2(2.0, 3.0, 0.0)
    b = progress.blocker(pose, (2.5, 3.0), 0.5, [(2.4, 3.5)], PC, R)
    assert b is not None
    body, wall = b.discs
    assert body == pytest.approx((2.5 + PC.body_m, 3.0, R + PC.body_m + PC.margin_m))
    assert wall == pytest.approx((2.4, 3.5, R + PC.margin_m))  # an unmapped return: a wall, not a body
    assert progress.blocker(pose, (4.0, 3.0), 2.0, [], PC, R) is None  # nothing near ahead
    assert progress.blocker(pose, None, 0.5, [], PC, R) is None


def test_backing_needs_room_and_no_robot_behind() -> None:
    pose = Pose2(2.0, 3.0, 0.0)
    assert progress.behind_clear(pose, True, [(3.0, 3.0)], PC, R)  # a robot ahead does not matter
    assert not progress.behind_clear(pose, True, [(1.5, 3.0)], PC, R)
    assert not progress.behind_clear(pose, False, [], PC, R)


def test_front_point_is_the_limiting_return_in_the_team_frame() -> None:
    pose = Pose2(2.0, 3.0, math.pi / 2)
    around = surroundings(scan_of_disc(pose, (2.0, 4.0), R), pose, PLANNER, R, NavConfig(), False)
    assert around.front_point is not None
    assert around.front_point == pytest.approx((2.0, 4.0 - R), abs=0.02)


def test_a_robot_giving_way_waits_wait_s_then_plans_round_the_keeper() -> None:
    n = Navigator(P2, PLANNER, ROBOT, NavConfig())
    pose = Pose2(2.0, 3.0, 0.0)
    keeper = (3.0, 3.5)
    nav = NavState(avoidance=Avoidance(P1, keeper, 1, 0.77, 0.0, spot=(2.0, 3.0)))
    around = move.Surroundings()  # nothing ahead: it stands aside
    stuck_at = None
    for k in range(150):
        nav, cmd = move.recover((nav, (0.0, 0.0)), n, pose, around, (10.0, 3.0), 0.1 * k, [keeper])
        if nav.progress.stuck:
            stuck_at = 0.1 * k
            break
        assert cmd == (0.0, 0.0)
    assert stuck_at == pytest.approx(PC.wait_s, abs=0.15)
    assert nav.avoidance is None and nav.path == ()
    (b,) = nav.progress.blocks
    assert b.discs[0][:2] == keeper


def test_the_evader_is_left_alone_by_default() -> None:
    cfg = NavConfig()
    body, goal = (3.2, 3.0), (10.0, 3.0)
    n = Navigator(E0, PLANNER, ROBOT, cfg)
    pose, nav = Pose2(2.6, 3.0, 0.0), NavState()
    for k in range(80):
        around = surroundings(scan_of_disc(pose, body, R), pose, PLANNER, R, cfg, watch_unmapped=False)
        nav, _ = move.go(nav, n, pose, around, goal, 0.1 * k, 0.5, 2.0, ())
    assert nav.progress == Progress()


@pytest.mark.slow
def test_a_pursuer_killed_in_the_way_does_not_stop_the_other() -> None:
    """Lock-step, ground-truth poses, seed 7: pursuer 1 killed at t = 21 s stays where it died
    and the evader hides behind it; before issue 17 pursuer 2 stood in front of the body, 0.6 m
    from it, from t = 36 s to the time-out. Now it never stands still for long while its goal is
    away (whether it captures depends on where the evader hides, not on the navigation)."""
    from sim_agent.run.lockstep import LockstepGame

    cfg = load_config(None, sim={"seed": 7}, game={"max_time_s": 120.0})
    g = LockstepGame(cfg, localization="truth")
    stuck, still_s, longest_s = 0, 0.0, 0.0
    while g.referee.over is None:
        if P1 in g.runners and g.world.time_s >= 21.0 - 1e-9:
            g.kill(P1)
        g.cycle()
        st, body = g.runners[P2].state, g.world.robots[P2]
        stuck = max(stuck, st.nav.progress.stuck)
        goal = st.nav.goal
        away = goal is not None and math.dist(goal, (body.pose.x_m, body.pose.y_m)) > PC.arrived_m
        still_s = still_s + 0.1 if away and abs(body.v_mps) < 0.02 else 0.0
        longest_s = max(longest_s, still_s)
    assert longest_s < PC.window_s + 3.0  # the window, then backing off or turning onto the new path
    assert stuck >= 1  # by recovering


def test_near_unmapped_returns_are_what_the_map_does_not_have() -> None:
    pose = Pose2(2.0, 3.0, 0.0)
    around = surroundings(scan_of_disc(pose, (2.9, 3.0), R), pose, PLANNER, R, NavConfig(), False)
    assert around.near_unmapped
    assert all(math.dist(p, (2.9, 3.0)) == pytest.approx(R, abs=0.02) for p in around.near_unmapped)
    cells = {(math.floor(x / PC.spacing_m), math.floor(y / PC.spacing_m)) for x, y in around.near_unmapped}
    assert len(cells) == len(around.near_unmapped)  # thinned: one per cell
    # a return on the room's own wall (1 m ahead) is on the map
    wall = Pose2(11.0, 3.0, 0.0)
    far = surroundings(scan_of_disc(wall, (12.0, 3.0), 0.06), wall, PLANNER, R, NavConfig(), False)
    assert far.front_point is not None and far.near_unmapped == ()


def test_a_goal_inside_the_overlay_moves_to_the_nearest_free_node() -> None:
    block = Block(((5.0, 3.0, 0.64),), math.inf)
    goal = progress.free_goal((5.2, 3.0), [block], PLANNER.node_x_m, PLANNER.node_y_m, PC.goal_reach_m)
    assert math.dist(goal, (5.0, 3.0)) >= 0.64
    assert math.dist(goal, (5.2, 3.0)) < (0.64 - 0.2) + PLANNER.resolution_m  # the nearest free node
    assert goal[0] > 5.0  # on the goal's side of the body
    assert progress.free_goal((8.0, 3.0), [block], PLANNER.node_x_m, PLANNER.node_y_m, 1.5) == (8.0, 3.0)
    # the path's margin does not keep the robot from its goal: only the body itself does
    near = progress.free_goal((5.2, 3.0), [block], PLANNER.node_x_m, PLANNER.node_y_m, 1.5, PC.margin_m)
    assert 0.64 - PC.margin_m <= math.dist(near, (5.0, 3.0)) < math.dist(goal, (5.0, 3.0))
    xs, ys = PLANNER.node_x_m, PLANNER.node_y_m
    assert progress.free_goal((5.6, 3.0), [block], xs, ys, 1.5, PC.margin_m) == (5.6, 3.0)  # 0.6 > 0.52
