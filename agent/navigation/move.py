"""Move To Destination with Collision Avoidance on limit cycles (the paper, section III.B).

The navigation state of one robot (goal, planned path, active limit cycle) and the functions
that advance it by one tick: :func:`go` (Move To Destination on a path planned on the known
map), :func:`navigate` (the same, switching to a limit cycle round a robot or an unmapped
obstacle that obstructs the way, with the dynamic role rule) and :func:`give_way` (ours:
stepping aside where walls leave no room for the cycle). :func:`baseline_discs` is the
platform's re-planning round obstructing robots, used by the baseline policies. Both
:func:`go` and :func:`navigate` end in :func:`recover` (issue 17): a pursuer that makes no
progress plans round what blocks it (:mod:`agent.navigation.progress`).

Pure: every function takes the state it advances and returns a new one with the command
(v in m/s, w in rad/s); nothing is mutated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from agent.config import RobotConfig
from agent.maps.planning import PlanningGrid
from agent.navigation import limit_cycle, progress, safety
from agent.navigation.follow import FollowerConfig, carrot_index, drive_to
from agent.navigation.limit_cycle import Avoidance, Mover
from agent.navigation.progress import Progress, ProgressConfig
from agent.types import Point, Pose2, RobotId, Role

Disc = tuple[float, float, float]  # (x, y, radius) in metres
Command = tuple[float, float]  # (v m/s, w rad/s)


@dataclass(frozen=True, slots=True)
class NavConfig:
    """Tuning of Move To Destination and Collision Avoidance (SI units)."""

    straight_m: float = 6.0  # goals nearer than this are driven to straight when the segment is clear
    cycle_margin_m: float = 0.25  # pursuer cycle radius = two robot radii + this
    influence_m: float = 1.5  # robots farther than the cycle radius + this are not avoided
    evader_cycle_margin_m: float = 0.5  # the evader's cycle radius r = r_s + this (r > r_s, III.C)
    probe_m: float = 0.6  # the cycle's flow must stay on traversable cells this far ahead
    blocked_turn_radps: float = 0.6  # turn rate on the spot when a return blocks the way ahead
    min_lookahead_m: float = 0.3  # the carrot is never nearer (the follower would oscillate)
    give_way_margin_m: float = 0.12  # a robot standing aside is planned round at 2 radii + this
    give_way_line_m: float = 0.6  # a spot to step aside to lies this far off the keeper's way
    static_reach_m: float = 0.35  # unmapped returns within radius + this of a known robot are that robot
    body_margin_m: float = 0.03  # the body swept ahead for the front clearance: radius + this
    static_range_m: float = 1.5  # unmapped laser returns nearer than this can be static obstacles
    unmapped_clearance_m: float = 0.3  # ... when this far from any mapped wall
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    progress: ProgressConfig = field(default_factory=ProgressConfig)


@dataclass(frozen=True, slots=True)
class Surroundings:
    """What the laser says about the way ahead this tick (robot frame, metres).

    ``front_clearance_m``: how far the centre can drive straight before the body touches a
    return, plus the radius; ``front_side`` +1 when that return is on the left, -1 on the
    right; ``unmapped`` the nearest return ahead that the known map does not explain (team
    frame), a candidate static obstacle; ``front_point`` the limiting return (team frame; None
    without a pose or a return), what blocks the robot when it makes no progress;
    ``near_unmapped`` the returns within ``progress.reach_m`` that the map does not explain
    (team frame, thinned), which it then plans round too.
    """

    front_clearance_m: float = math.inf
    front_side: float = 0.0
    unmapped: Point | None = None
    front_point: Point | None = None
    near_unmapped: tuple[Point, ...] = ()


@dataclass(frozen=True, slots=True)
class NavState:
    """One robot's navigation between ticks: its goal, the planned path (passed points
    dropped), the goal and time it was planned for, the number of discs it went round, the
    active limit cycle and the no-progress detector (:mod:`agent.navigation.progress`)."""

    goal: Point | None = None
    path: tuple[Point, ...] = ()
    path_goal: Point | None = None
    path_stamp_s: float = -math.inf
    n_avoiding: int = 0
    avoidance: Avoidance | None = None
    progress: Progress = field(default_factory=Progress)


@dataclass(frozen=True, slots=True)
class Navigator:
    """What navigation needs that does not change in a game."""

    me: RobotId
    planner: PlanningGrid
    robot: RobotConfig
    cfg: NavConfig = field(default_factory=NavConfig)


def stopped(nav: NavState) -> NavState:
    """No goal, no path, no cycle (the game is over, or the robot idles)."""
    return replace(nav, goal=None, path=(), avoidance=None, progress=Progress())


def go(
    nav: NavState,
    n: Navigator,
    pose: Pose2,
    around: Surroundings,
    goal: Point,
    now: float,
    speed: float,
    replan_s: float,
    discs: Sequence[Disc],
    stop_at_m: float = 0.0,
) -> tuple[NavState, Command]:
    """Move To Destination: straight when the goal is near (``straight_m``) and the segment is
    clear, else along a path planned on the inflated map that goes round ``discs`` (and the
    no-progress overlay); a robot that gets stuck re-plans or backs off (:func:`recover`)."""
    out = _go(nav, n, pose, around, goal, now, speed, replan_s, discs, stop_at_m)
    return recover(out, n, pose, around, goal, now, [(x, y) for x, y, _ in discs])


def _go(
    nav: NavState,
    n: Navigator,
    pose: Pose2,
    around: Surroundings,
    goal: Point,
    now: float,
    speed: float,
    replan_s: float,
    discs: Sequence[Disc],
    stop_at_m: float = 0.0,
) -> tuple[NavState, Command]:
    """:func:`go` without the no-progress watch (the limit-cycle navigation calls it)."""
    cfg = n.cfg
    blocks = progress.active(nav.progress, now)
    if blocks:  # the no-progress overlay: plan round it, and never aim into it
        discs = [*discs, *(d for b in blocks for d in b.discs)]
        pl = n.planner
        pc = cfg.progress
        goal = progress.free_goal(goal, blocks, pl.node_x_m, pl.node_y_m, pc.goal_reach_m, pc.margin_m)
    here = (pose.x_m, pose.y_m)
    planner = n.planner
    path = nav.path
    if (
        math.dist(here, goal) < cfg.straight_m
        and planner.segment_clear(here, goal)
        and not any(near_segment((x, y), here, goal, r) for x, y, r in discs)
    ):
        path, stamp, pgoal = (goal,), now, goal
    elif (
        not path
        or nav.path_goal is None
        or math.dist(nav.path_goal, goal) > max(0.5, 0.25 * math.dist(here, goal))
        or now - nav.path_stamp_s > (min(replan_s, 2.0) if discs else replan_s)
        or len(discs) != nav.n_avoiding
    ):
        path, stamp, pgoal = planner.plan(here, goal, tuple(discs)), now, goal
    else:
        stamp, pgoal = nav.path_stamp_s, nav.path_goal
    if not path:
        return replace(nav, goal=goal, path=path, path_goal=pgoal, path_stamp_s=stamp,
                       n_avoiding=len(discs)), (0.0, 0.0)
    # look ahead no farther than the walls are away, so the carrot never cuts a corner of a
    # narrow passage
    lookahead = min(cfg.follower.lookahead_m, max(cfg.min_lookahead_m, planner.clearance_at(*here)))
    closest, k = carrot_index(path, pose, lookahead)
    target = path[k]
    if closest:  # drop the points already passed (the follower's work stays small)
        path = path[closest:]
    nav = replace(nav, goal=goal, path=path, path_goal=pgoal, path_stamp_s=stamp, n_avoiding=len(discs))
    v, w = drive_to(pose, target, speed, n.robot.max_w_radps, cfg.follower, stop_at_m)
    if v > 0.0 and around.front_clearance_m < safety.STOP_CLEARANCE_M + 0.05:
        # blocked ahead (a corner of a narrow passage): turn away from the return on the spot
        # instead of pushing on; the follower turns back toward the way once it is clear
        v, w = 0.0, -cfg.blocked_turn_radps * around.front_side
    return nav, (v, w)


def way_ahead(path: tuple[Point, ...], here: Point, distance_m: float) -> Point:
    """The point ``distance_m`` along ``path`` from ``here`` (its end if shorter)."""
    left = distance_m
    prev = here
    for q in path:
        seg = math.dist(prev, q)
        if seg >= left:
            t = left / seg
            return prev[0] + t * (q[0] - prev[0]), prev[1] + t * (q[1] - prev[1])
        left -= seg
        prev = q
    return prev


def navigate(
    nav: NavState,
    n: Navigator,
    pose: Pose2,
    around: Surroundings,
    goal: Point,
    now: float,
    speed: float,
    replan_s: float,
    movers: Sequence[Mover],
    radius_m: float,
    yield_always: bool,
    known: Sequence[Point] = (),
) -> tuple[NavState, Command]:
    """The paper's navigation: Move To Destination on the planned path, switching to
    Collision Avoidance on a limit cycle around a robot that obstructs the way (the dynamic
    role rule of :func:`limit_cycle.must_avoid`; ``yield_always``: this robot gives way to
    every one, as the evader does) or around an unmapped obstacle seen by the laser (unless it
    lies at one of the ``known`` robot positions).

    The cycle's direction comes from eq. (16)-(17) at the start of the avoidance and is kept
    until it ends (hysteresis); the avoidance ends once the obstacle is passed
    (:func:`limit_cycle.passed`) or out of reach. Where walls leave no room for the cycle (the
    flow points into a non-traversable cell within ``probe_m``), the robot keeps its role but
    instead plans round a standing obstacle, or steps aside for a moving one and waits
    (:func:`give_way`; ours). A pursuer plans round the robots standing aside for it. The
    evader plans round the pursuers within 5 m and takes the cycle where there is room.

    A robot that makes no progress re-plans round what blocks it, or backs off first
    (:func:`recover`); bodies in that overlay are planned round, not circled."""
    out = _navigate(nav, n, pose, around, goal, now, speed, replan_s, movers, radius_m, yield_always, known)
    others = [m.position for m in movers] + list(known)
    return recover(out, n, pose, around, goal, now, others)


def _navigate(
    nav: NavState,
    n: Navigator,
    pose: Pose2,
    around: Surroundings,
    goal: Point,
    now: float,
    speed: float,
    replan_s: float,
    movers: Sequence[Mover],
    radius_m: float,
    yield_always: bool,
    known: Sequence[Point],
) -> tuple[NavState, Command]:
    """:func:`navigate` without the no-progress watch."""
    cfg = n.cfg
    blocks = progress.active(nav.progress, now)
    here = (pose.x_m, pose.y_m)
    discs: list[Disc]
    if yield_always:
        discs = [(*m.position, radius_m) for m in movers if math.dist(here, m.position) < 5.0]
    else:  # plan round the robots standing aside for me (giving way, they are static obstacles)
        wide = 2.0 * n.robot.radius_m + cfg.give_way_margin_m
        discs = [
            (*m.position, wide) for m in movers
            if m.avoiding == n.me and math.hypot(*m.velocity) < 0.05 and math.dist(here, m.position) < 3.0
        ]
    way = way_ahead(nav.path, here, 2.0) if nav.path else goal
    dx, dy = way[0] - here[0], way[1] - here[1]
    norm = math.hypot(dx, dy)
    vel = (speed * dx / norm, speed * dy / norm) if norm > 1e-6 else (0.0, 0.0)
    cur = nav.avoidance
    me = Mover(n.me, here, vel, goal, cur.obstacle if cur is not None else None)
    best: tuple[float, Mover | None, Point, Point, float] | None = None
    for m in movers:
        d = math.dist(here, m.position)
        if d > radius_m + cfg.influence_m:
            continue
        slow = math.hypot(*m.velocity) < cfg.progress.moving_mps
        if blocks and slow and progress.inside(m.position, blocks):
            continue  # it stopped in my way and made me stuck: the path goes round it
        keep = (
            cur is not None
            and cur.obstacle == m.rid
            and not limit_cycle.passed(here, way, m.position, radius_m)
            and (yield_always or m.avoiding != n.me or limit_cycle.yields(me, m))
        )
        if yield_always:
            hit = limit_cycle.obstructs(here, vel, m.position, m.velocity, radius_m)
        else:
            hit = limit_cycle.must_avoid(me, m, radius_m)
        if (keep or hit) and (best is None or d < best[0]):
            best = (d, m, m.position, m.velocity, radius_m)
    static = static_obstacle(around, known, n.robot.radius_m + cfg.static_reach_m)
    if static is not None and progress.inside(static, blocks):
        static = None  # the overlay's path goes round it
    if static is not None:
        r_static = n.robot.radius_m + cfg.cycle_margin_m
        d = math.dist(here, static)
        keep = cur is not None and cur.obstacle is None
        keep = keep and not limit_cycle.passed(here, way, static, r_static)
        hit = limit_cycle.obstructs(here, vel, static, (0.0, 0.0), r_static)
        if (keep or hit) and (best is None or d < best[0]):
            best = (d, None, static, (0.0, 0.0), r_static)
    if best is None:
        return _go(replace(nav, avoidance=None), n, pose, around, goal, now, speed, replan_s, discs)
    _, other, centre, cvel, radius = best
    rid = other.rid if other is not None else None
    if cur is not None and cur.obstacle == rid:
        sigma, since, spot = cur.sigma, cur.since_s, cur.spot
    else:
        sigma, since, spot = limit_cycle.choose_sigma(limit_cycle.rho(here, way, centre)), now, None
    nav = replace(nav, avoidance=Avoidance(rid, centre, sigma, radius, since, spot), goal=goal)
    heading = limit_cycle.heading(here, centre, cvel, sigma, radius, speed)
    probe = (here[0] + cfg.probe_m * math.cos(heading), here[1] + cfg.probe_m * math.sin(heading))
    if spot is None and n.planner.segment_clear(here, probe):
        return nav, limit_cycle.control(
            pose, centre, cvel, sigma, radius, speed, n.robot.max_w_radps, cfg.follower.k_heading
        )
    if yield_always:
        return _go(nav, n, pose, around, goal, now, speed, replan_s, discs)
    if other is None or math.hypot(*cvel) < 0.05:
        return _go(nav, n, pose, around, goal, now, speed, replan_s, [(*centre, radius)])
    return give_way(nav, n, pose, other, speed)


def recover(
    out: tuple[NavState, Command],
    n: Navigator,
    pose: Pose2,
    around: Surroundings,
    goal: Point,
    now: float,
    others: Sequence[Point],
) -> tuple[NavState, Command]:
    """The no-progress watch on this tick's navigation (:func:`progress.watch`): a robot that
    wants to move (its goal farther than ``arrived_m``) and has not got anywhere for
    ``window_s`` puts what blocks it (the laser's limiting return ahead) into the planner's
    overlay and re-plans on the next tick (path and limit cycle dropped), backing off first
    when it is pressed against it and there is room behind, on the map and clear of the
    robots in ``others``. A robot giving way waits ``wait_s`` for the keeper, then plans round
    it as a stopped body."""
    nav, cmd = out
    pc = n.cfg.progress
    if not pc.enabled or (n.me.role is Role.EVADER and not pc.evader):
        return out
    here = (pose.x_m, pose.y_m)
    a = nav.avoidance
    wants = math.dist(here, goal) > pc.arrived_m
    front = around.front_point
    if a is not None and a.spot is not None:  # giving way: if anything blocks, the keeper does
        block: progress.Block | None = progress.Block(
            ((*a.centre, n.robot.radius_m + pc.body_m + pc.margin_m),), math.inf
        )
        front_m, window = math.inf, pc.wait_s
    else:
        block = progress.blocker(pose, front, around.front_clearance_m, around.near_unmapped, pc,
                                 n.robot.radius_m)
        front_m = math.dist(here, front) if front is not None else math.inf
        window = pc.window_s
    behind = progress.behind_point(pose, pc)
    # room behind on the map: the body fits there, or backing brings it no nearer the walls
    room = n.planner.clearance_at(*behind) > min(n.robot.radius_m, n.planner.clearance_at(*here))
    can_back = progress.behind_clear(pose, room, others, pc, n.robot.radius_m)
    verdict = progress.watch(nav.progress, pose, goal, now, wants, block, can_back, front_m, pc, window)
    nav = replace(nav, progress=verdict.progress)
    if verdict.stuck:
        nav = replace(nav, path=(), avoidance=None)
    if verdict.backing:
        return nav, (-pc.backoff_mps, 0.0)
    return nav, cmd


def give_way(
    nav: NavState, n: Navigator, pose: Pose2, keeper: Mover, speed: float
) -> tuple[NavState, Command]:
    """No room for the limit cycle round a moving robot (a corridor, a door): step aside to the
    nearest spot clear of its way and wait there until it has passed (ours)."""
    a = nav.avoidance
    assert a is not None
    here = (pose.x_m, pose.y_m)
    planner = n.planner
    spot = a.spot
    if spot is None:
        spot = here
        spots = limit_cycle.give_way_spot(
            planner.node_x_m, planner.node_y_m, here, keeper, n.cfg.give_way_line_m
        )
        for i in spots[:20]:
            p = (float(planner.node_x_m[i]), float(planner.node_y_m[i]))
            if planner.segment_clear(here, p):
                spot = p
                break
        nav = replace(nav, avoidance=replace(a, spot=spot))
    if math.dist(here, spot) < 0.15:
        return nav, (0.0, 0.0)
    return nav, drive_to(pose, spot, speed, n.robot.max_w_radps, n.cfg.follower, stop_at_m=0.05)


def static_obstacle(around: Surroundings, known: Sequence[Point], reach_m: float) -> Point | None:
    """The laser's unmapped return, unless it lies within ``reach_m`` of a known robot (a
    teammate's shared pose, or the evader estimate: pursuers close in on it, they do not go
    round it)."""
    p = around.unmapped
    if p is None or any(math.dist(p, q) < reach_m for q in known):
        return None
    return p


def near_segment(p: Point, a: Point, b: Point, radius_m: float) -> bool:
    """True when point ``p`` lies within ``radius_m`` of segment a-b."""
    ax, ay, bx, by = a[0], a[1], b[0], b[1]
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0.0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (ay + t * dy)) < radius_m


@dataclass(frozen=True, slots=True)
class Neighbour:
    """A teammate as the baseline re-planning sees it: id, shared pose and speed."""

    rid: RobotId
    pose: Pose2
    v_mps: float


def baseline_discs(
    me: RobotId, pose: Pose2, path: tuple[Point, ...], goal: Point, others: Sequence[Neighbour],
    radius_m: float,
) -> list[Disc]:
    """Robots this pursuer plans around: the platform's navigation, used by the baseline
    policies (global-max, local-max).

    An approximation of the paper's role rule (section III.B.3) by re-planning: when P_i
    obstructs P_j's way, P_j plans round it and P_i keeps its course. Obstruction = lying
    within two radii plus a margin of the next 3 m of the way, now or 1 s ahead at the shared
    velocity; when each obstructs the other, the lower id keeps its course.
    """
    here = (pose.x_m, pose.y_m)
    reach = 2.0 * radius_m + 0.1
    way = (here, *path) if path else (here, goal)
    discs: list[Disc] = []
    for p in others:
        there = (p.pose.x_m, p.pose.y_m)
        if math.dist(here, there) > 4.0 or safety.has_priority(me, p.rid):
            continue
        ahead = (
            there[0] + p.v_mps * math.cos(p.pose.theta_rad),
            there[1] + p.v_mps * math.sin(p.pose.theta_rad),
        )
        near = [q for q in way if math.dist(here, q) < 3.0] or [way[-1]]
        if any(
            near_segment(q, near[i], near[i + 1], reach)
            for q in (there, ahead)
            for i in range(len(near) - 1)
        ) or math.dist(here, there) < reach + 0.3:
            discs.append((*there, reach))
            discs.append((*ahead, reach))
    return discs
