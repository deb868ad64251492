"""The agent core: ``step(state, inputs, now) -> (state, outputs)``.

Deterministic and free of I/O: no sockets, files, clocks, threads or global randomness.
Randomness (the evader's wandering) comes from generators seeded by (seed, tick), so the same
inputs give the same outputs on a robot, in multi-process simulation and in lock-step.

One step folds the inputs into the state (pose, peers, evader sightings, game over), decides
what to do (search, pursue, flee, stop), plans a path on the known map, follows it, gates the
command through the safety rules and emits the messages for the team.
"""

from __future__ import annotations

import math
import copy
from dataclasses import dataclass, field

import numpy as np

from agent.config import Config
from agent.coordination import pursuit
from agent.coordination.evasion import flee_target
from agent.coordination.messages import EvaderReport, GameOver, Message, RobotState
from agent.coordination.navigation import (
    FollowerConfig,
    PlanningGrid,
    Point,
    build_planning_grid,
    carrot,
    drive_to,
)
from agent.coordination.search import SearchPlan, build_search_plan, my_stretch, next_waypoint
from agent.core import safety
from agent.core.types import (
    DetectionSet,
    LaserScan,
    Odometry,
    Pose2,
    Role,
    RobotId,
    wrap_angle,
)
from agent.maps.grid import OccupancyGrid
from agent.viz.events import VizItem, VizLines, VizPoints, VizText

PEER_STALE_S = 3.0
REVISIT_S = 120.0
WAYPOINT_REACHED_M = 1.0


@dataclass(frozen=True, slots=True)
class AgentContext:
    """What does not change during a game: config, the known map and what is built from it."""

    me: RobotId
    config: Config
    grid: OccupancyGrid
    planner: PlanningGrid
    search: SearchPlan
    start_pose: Pose2
    localization: str = "truth"
    seed: int = 0
    follower: FollowerConfig = field(default_factory=FollowerConfig)


def build_context(
    me: RobotId,
    config: Config,
    grid: OccupancyGrid,
    start_pose: Pose2,
    localization: str = "truth",
    seed: int = 0,
    seeds: list[Point] | None = None,
) -> AgentContext:
    """Precompute the planning graph and the search plan (once per game, tens of ms)."""
    if localization not in ("truth", "odometry"):
        raise ValueError(f"localization must be 'truth' or 'odometry', got {localization!r}")
    g = config.game
    planner = build_planning_grid(
        grid,
        config.robot.radius_m,
        g.clearance_margin_m,
        g.planning_resolution_m,
        seeds=seeds or [(start_pose.x_m, start_pose.y_m)],
    )
    return AgentContext(
        me, config, grid, planner, build_search_plan(planner, g.search_spacing_m),
        start_pose, localization, seed,
    )


@dataclass(frozen=True, slots=True)
class Sighting:
    """The latest evader position estimate (team frame) and who made it, when."""

    position: Point
    stamp_s: float
    observer: RobotId
    covariance: tuple[float, float, float, float] | None = None


@dataclass(slots=True)
class AgentState:
    """Everything the agent remembers between ticks.

    :func:`step` never modifies the state it is given: it works on a shallow copy and
    replaces (never mutates) the dicts and tuples inside.
    """

    ctx: AgentContext
    tick: int = 0
    pose: Pose2 | None = None
    v_mps: float = 0.0
    w_radps: float = 0.0
    phase: str = "search"
    peers: dict[RobotId, RobotState] = field(default_factory=dict)
    peer_seen_s: dict[RobotId, float] = field(default_factory=dict)
    lost: frozenset[RobotId] = frozenset()
    sighting: Sighting | None = None
    own_sighting_s: float = -math.inf
    visits: dict[int, float] = field(default_factory=dict)
    goal: Point | None = None
    path: tuple[Point, ...] = ()
    path_goal: Point | None = None
    path_stamp_s: float = -math.inf
    waypoint: int | None = None
    n_avoiding: int = 0
    front_clearance_m: float = math.inf
    game_over: GameOver | None = None
    camera_pan_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class Inputs:
    """What arrived since the last tick, oldest first within each kind."""

    odometry: tuple[Odometry, ...] = ()
    scans: tuple[LaserScan, ...] = ()
    detections: tuple[DetectionSet, ...] = ()
    messages: tuple[Message, ...] = ()
    peers_lost: tuple[RobotId, ...] = ()
    faults: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class Outputs:
    """What the runner must do after this tick."""

    command: tuple[float, float]
    publish: tuple[Message, ...] = ()
    camera_pan_rad: float = 0.0
    viz: tuple[VizItem, ...] = ()
    log: tuple[tuple[str, str], ...] = ()


def initial_state(ctx: AgentContext) -> AgentState:
    return AgentState(ctx=ctx)


def step(state: AgentState, inputs: Inputs, now: float) -> tuple[AgentState, Outputs]:
    """Advance the agent by one tick at time ``now`` (s, the agent's clock)."""
    state = copy.copy(state)
    ctx = state.ctx
    log: list[tuple[str, str]] = []
    publish: list[Message] = []
    state = _fold_odometry(state, inputs.odometry)
    state = _fold_scans(state, inputs.scans)
    state = _fold_messages(state, inputs.messages, now, log)
    state = _fold_lost(state, inputs.peers_lost, log)
    state, reports = _fold_detections(state, inputs.detections)
    publish.extend(reports)
    for fault in inputs.faults:
        log.append(("WARN", f"driver fault: {fault}"))
    state.tick += 1

    if state.pose is None:
        return state, Outputs((0.0, 0.0), tuple(publish), log=tuple(log))

    if state.game_over is None:
        over = _check_capture(state, now)
        if over is not None:
            publish.append(over)
            log.append(("INFO", f"capture announced: {over.captured_by} at d={over.distance_m:.2f} m"))
            state.game_over = over

    if state.game_over is not None:
        state.phase, state.path, state.goal = "stopped", (), None
        v, w = 0.0, 0.0
    elif ctx.me.role is Role.PURSUER:
        state, (v, w) = _pursuer_decide(state, now)
    else:
        state, (v, w) = _evader_decide(state, now)

    if state.game_over is None:
        v, w = safety.gate(
            v,
            w,
            pose=state.pose,
            me=ctx.me,
            peers=_fresh_peers(state, now),
            front_clearance_m=state.front_clearance_m,
            limits=ctx.config.robot,
            faults=bool(inputs.faults),
        )
    state.v_mps, state.w_radps = v, w
    state.camera_pan_rad = _camera_pan(state, now)
    publish.append(_own_state(state, now))
    return state, Outputs(
        (v, w), tuple(publish), state.camera_pan_rad, _viz(state), tuple(log)
    )


# ---------------------------------------------------------------- input folding


def _fold_odometry(state: AgentState, odom: tuple[Odometry, ...]) -> AgentState:
    if not odom:
        return state
    last = odom[-1]
    if state.ctx.localization == "truth" and last.truth is not None:
        pose = last.truth
    else:
        pose = state.ctx.start_pose.compose(last.pose)
    state.pose = pose
    return state


def _fold_scans(state: AgentState, scans: tuple[LaserScan, ...]) -> AgentState:
    """Free distance straight ahead: the nearest laser return inside the band the robot's
    body sweeps when driving forward (robot radius + 5 cm each side)."""
    if not scans:
        return state
    s = scans[-1]
    valid = s.ranges_m > 0.02
    if s.flags is not None:
        valid &= s.flags == 0
    b = s.bearings_rad[valid] + s.mount.theta_rad
    r = s.ranges_m[valid]
    x = s.mount.x_m + r * np.cos(b)
    y = s.mount.y_m + r * np.sin(b)
    band = (x > 0.0) & (np.abs(y) < state.ctx.config.robot.radius_m + 0.05)
    state.front_clearance_m = float(x[band].min()) if band.any() else math.inf
    return state


def _fold_messages(
    state: AgentState, msgs: tuple[Message, ...], now: float, log: list[tuple[str, str]]
) -> AgentState:
    if not msgs:
        return state
    peers, seen = dict(state.peers), dict(state.peer_seen_s)
    sighting, over, lost = state.sighting, state.game_over, state.lost
    for m in msgs:
        if m.sender == state.ctx.me:
            continue
        if isinstance(m, RobotState):
            peers[m.sender] = m
            seen[m.sender] = now
            if m.sender in lost:
                lost = lost - {m.sender}
                log.append(("INFO", f"peer {m.sender} is back"))
        elif isinstance(m, EvaderReport):
            if m.position is not None and (sighting is None or m.stamp_s > sighting.stamp_s):
                sighting = Sighting(m.position, m.stamp_s, m.sender, m.covariance)
        elif isinstance(m, GameOver) and over is None:
            over = m
            log.append(("INFO", f"game over ({m.reason}) announced by {m.sender}"))
    state.peers, state.peer_seen_s, state.lost = peers, seen, lost
    state.sighting, state.game_over = sighting, over
    return state


def _fold_lost(
    state: AgentState, lost: tuple[RobotId, ...], log: list[tuple[str, str]]
) -> AgentState:
    if not lost:
        return state
    peers = {k: v for k, v in state.peers.items() if k not in lost}
    seen = {k: v for k, v in state.peer_seen_s.items() if k not in lost}
    for r in lost:
        log.append(("WARN", f"peer {r} lost; search split among the rest"))
    state.peers, state.peer_seen_s = peers, seen
    state.lost = state.lost | frozenset(lost)
    return state


def _fold_detections(
    state: AgentState, sets: tuple[DetectionSet, ...]
) -> tuple[AgentState, list[Message]]:
    if not sets or state.pose is None or state.ctx.me.role is not Role.PURSUER:
        return state, []
    reports: list[Message] = []
    sighting, own = state.sighting, state.own_sighting_s
    pose = state.pose
    for ds in sets:
        min_conf = state.ctx.config.game.min_detection_confidence
        best = max((d for d in ds.detections if d.confidence >= min_conf), key=lambda d: d.confidence, default=None)
        pos: Point | None = None
        cov: tuple[float, float, float, float] | None = None
        if best is not None and best.range_m is not None:
            bearing = pose.theta_rad + best.bearing_rad
            c, s = math.cos(bearing), math.sin(bearing)
            pos = (pose.x_m + best.range_m * c, pose.y_m + best.range_m * s)
            # polar -> Cartesian covariance (range along c,s; bearing across)
            sr2, sb2 = best.sigma_range_m**2, (best.range_m * best.sigma_bearing_rad) ** 2
            cov = (c * c * sr2 + s * s * sb2, c * s * (sr2 - sb2), c * s * (sr2 - sb2), s * s * sr2 + c * c * sb2)
            if sighting is None or ds.stamp_s >= sighting.stamp_s:
                sighting = Sighting(pos, ds.stamp_s, state.ctx.me, cov)
            own = ds.stamp_s
        reports.append(
            EvaderReport(
                state.ctx.me, ds.stamp_s, pose, pos, cov, ds.camera_pan_rad, ds.fov_rad, ds.max_range_m
            )
        )
    state.sighting, state.own_sighting_s = sighting, own
    return state, reports


# ---------------------------------------------------------------- decisions


def _fresh_peers(state: AgentState, now: float) -> list[RobotState]:
    return [
        p for r, p in sorted(state.peers.items())
        if now - state.peer_seen_s.get(r, -math.inf) < PEER_STALE_S
    ]


def _check_capture(state: AgentState, now: float) -> GameOver | None:
    """Capture criterion d <= r_s, measured by whoever can: the pursuer from its own fresh
    detection, the evader from the pursuers' shared poses."""
    assert state.pose is not None
    r_s = state.ctx.config.game.capture_radius_m
    me = state.ctx.me
    here = (state.pose.x_m, state.pose.y_m)
    if me.role is Role.PURSUER:
        s = state.sighting
        if s is not None and s.observer == me and now - s.stamp_s <= 0.5:
            d = math.dist(here, s.position)
            if d <= r_s:
                return GameOver(me, now, "capture", me, d)
        return None
    for p in _fresh_peers(state, now):
        if p.sender.role is Role.PURSUER and now - p.stamp_s <= 0.5:
            d = math.dist(here, (p.pose.x_m, p.pose.y_m))
            if d <= r_s:
                return GameOver(me, now, "capture", p.sender, d)
    return None


def _team(state: AgentState, now: float) -> list[RobotId]:
    team = {state.ctx.me}
    team.update(p.sender for p in _fresh_peers(state, now) if p.sender.role is Role.PURSUER)
    return sorted(team)


def _covered(state: AgentState, now: float) -> frozenset[int]:
    mine = {i for i, t in state.visits.items() if now - t < REVISIT_S}
    for p in _fresh_peers(state, now):
        mine.update(p.visited)
    return frozenset(mine)


def _pursuer_decide(state: AgentState, now: float) -> tuple[AgentState, tuple[float, float]]:
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    g = ctx.config.game
    here = (pose.x_m, pose.y_m)
    s = state.sighting
    if s is not None and now - s.stamp_s < g.sighting_timeout_s:
        goal = pursuit.capture_point(s.position, here, 0.5 * g.capture_radius_m)
        state.phase = "pursue"
        return _go(state, goal, now, g.pursuer_speed_mps, replan_s=0.5, stop_at_m=0.0)

    visits = state.visits
    if state.waypoint is not None and math.dist(here, ctx.search.waypoints[state.waypoint]) < WAYPOINT_REACHED_M:
        visits = {**visits, state.waypoint: now}
    state.visits = visits
    if s is not None and now - s.stamp_s < 3 * g.sighting_timeout_s and math.dist(here, s.position) > 1.0:
        # lost the evader: look where it was last seen before sweeping again
        state.phase, state.waypoint = "search", None
        return _go(state, s.position, now, g.pursuer_speed_mps, replan_s=3.0)
    team = _team(state, now)
    mine = my_stretch(ctx.search, len(team), team.index(ctx.me))
    covered = _covered(state, now)
    here_wp = state.waypoint
    wp = next_waypoint(ctx.search, mine, covered, here_wp)
    if wp is None:  # everything swept recently: start the sweep again
        state.visits = {}
        wp = next_waypoint(ctx.search, mine, frozenset(), here_wp)
    assert wp is not None
    state.phase, state.waypoint = "search", wp
    return _go(state, ctx.search.waypoints[wp], now, g.pursuer_speed_mps, replan_s=5.0)


def _evader_decide(state: AgentState, now: float) -> tuple[AgentState, tuple[float, float]]:
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    g = ctx.config.game
    here = (pose.x_m, pose.y_m)
    hunters = [
        (p.pose.x_m, p.pose.y_m) for p in _fresh_peers(state, now) if p.sender.role is Role.PURSUER
    ]
    near = min((math.dist(here, h) for h in hunters), default=math.inf)
    if near < g.danger_distance_m:
        if state.phase != "flee" or now - state.path_stamp_s > 1.0 or state.goal is None:
            goal = flee_target(ctx.planner, here, hunters, g.evader_speed_mps / g.pursuer_speed_mps)
        else:
            goal = state.goal
        state.phase = "flee"
        return _go(state, goal, now, g.evader_speed_mps, replan_s=1.0)
    goal = state.goal
    if state.phase != "wander" or goal is None or math.dist(here, goal) < WAYPOINT_REACHED_M:
        rng = np.random.default_rng([ctx.seed, ctx.me.number, state.tick])
        goal = ctx.search.waypoints[int(rng.integers(len(ctx.search.waypoints)))]
    state.phase = "wander"
    return _go(state, goal, now, 0.6 * g.evader_speed_mps, replan_s=5.0)


def _go(
    state: AgentState,
    goal: Point,
    now: float,
    speed: float,
    replan_s: float,
    stop_at_m: float = 0.0,
) -> tuple[AgentState, tuple[float, float]]:
    """Move To Destination: straight when the segment is clear, else along a planned path
    that goes round the robots this one must give way to."""
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    here = (pose.x_m, pose.y_m)
    planner = ctx.planner
    discs = _obstacles(state, goal, now)
    path = state.path
    if planner.segment_clear(here, goal) and not any(_near_segment((x, y), here, goal, r) for x, y, r in discs):
        path, stamp, pgoal = (goal,), now, goal
    elif (
        not path
        or state.path_goal is None
        or math.dist(state.path_goal, goal) > 0.5
        or now - state.path_stamp_s > (min(replan_s, 1.0) if discs else replan_s)
        or len(discs) != state.n_avoiding
    ):
        path, stamp, pgoal = planner.plan(here, goal, discs), now, goal
    else:
        stamp, pgoal = state.path_stamp_s, state.path_goal
    state.goal, state.path, state.path_goal, state.path_stamp_s = goal, path, pgoal, stamp
    state.n_avoiding = len(discs)
    if not path:
        return state, (0.0, 0.0)
    target = carrot((here, *path), pose, ctx.follower.lookahead_m)
    return state, drive_to(pose, target, speed, ctx.config.robot.max_w_radps, ctx.follower, stop_at_m)


def _near_segment(p: Point, a: Point, b: Point, radius_m: float) -> bool:
    """True when point ``p`` lies within ``radius_m`` of segment a-b."""
    ax, ay, bx, by = a[0], a[1], b[0], b[1]
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0.0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (ay + t * dy)) < radius_m


def _obstacles(state: AgentState, goal: Point, now: float) -> list[tuple[float, float, float]]:
    """Robots this one plans around (x, y, radius in m).

    The paper's role rule (section III.B.3): when P_i obstructs P_j's way, P_j avoids it and
    P_i keeps its course as the dynamic obstacle. Ours: obstruction = lying within two radii
    plus a margin of the next 3 m of the way, now or 1 s ahead at the shared velocity; when
    each obstructs the other, the lower id keeps its course. The evader plans round every
    pursuer at r_s plus a margin.
    """
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    here = (pose.x_m, pose.y_m)
    r = ctx.config.robot.radius_m
    reach = 2.0 * r + 0.1
    way = (here, *state.path) if state.path else (here, goal)
    discs: list[tuple[float, float, float]] = []
    for p in _fresh_peers(state, now):
        if p.sender.role is not Role.PURSUER:
            continue
        there = (p.pose.x_m, p.pose.y_m)
        if ctx.me.role is Role.EVADER:
            discs.append((*there, ctx.config.game.capture_radius_m + 0.3))
            continue
        if math.dist(here, there) > 4.0 or safety.has_priority(ctx.me, p.sender):
            continue
        ahead = (
            there[0] + p.v_mps * math.cos(p.pose.theta_rad),
            there[1] + p.v_mps * math.sin(p.pose.theta_rad),
        )
        near = [q for q in way if math.dist(here, q) < 3.0] or [way[-1]]
        if any(
            _near_segment(q, near[i], near[i + 1], reach)
            for q in (there, ahead)
            for i in range(len(near) - 1)
        ) or math.dist(here, there) < reach + 0.3:
            discs.append((*there, reach))
            discs.append((*ahead, reach))
    return discs


def _camera_pan(state: AgentState, now: float) -> float:
    """Pan toward the evader while pursuing, otherwise sweep ±60° with an 8 s period."""
    pose, s = state.pose, state.sighting
    if pose is not None and s is not None and state.phase == "pursue":
        b = math.atan2(s.position[1] - pose.y_m, s.position[0] - pose.x_m)
        return max(-1.5, min(1.5, wrap_angle(b - pose.theta_rad)))
    return math.radians(60.0) * math.sin(2.0 * math.pi * now / 8.0)


def _own_state(state: AgentState, now: float) -> RobotState:
    assert state.pose is not None
    visited = tuple(sorted(i for i, t in state.visits.items() if now - t < REVISIT_S))
    return RobotState(
        state.ctx.me, now, state.pose, state.v_mps, state.w_radps, state.phase, state.goal, visited
    )


def _viz(state: AgentState) -> tuple[VizItem, ...]:
    me = state.ctx.me
    base = f"world/agents/{me.role.value}{me.number}"
    items: list[VizItem] = []
    if state.pose is not None and state.path:
        items.append(
            VizLines(f"{base}/path", (((state.pose.x_m, state.pose.y_m), *state.path),), (80, 160, 255))
        )
    if state.goal is not None:
        items.append(VizPoints(f"{base}/goal", (state.goal,), 0.12, (255, 200, 0), (state.phase,)))
    if state.sighting is not None and me.role is Role.PURSUER:
        items.append(VizPoints(f"{base}/evader_estimate", (state.sighting.position,), 0.2, (255, 60, 60)))
    if state.tick == 1:
        items.append(VizText("events", f"{me} started"))
    return tuple(items)
