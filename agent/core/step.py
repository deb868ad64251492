"""The agent core: ``step(state, inputs, now) -> (state, outputs)``.

Deterministic and free of I/O: no sockets, files, clocks, threads or global randomness.
Randomness (the random evader's destinations) comes from generators seeded by (seed, tick),
so the same inputs give the same outputs on a robot, in multi-process simulation and in
lock-step.

One step folds the inputs into the state (pose: SLAM on odometry and laser by default, with
the returns of known robots masked, else odometry or ground truth; peers and their shared SLAM
maps; camera frames into the evader belief; game over), decides what to do (the pursuit
policy of ``config.game.policy`` on the belief, the evasion policy of
``config.game.evader_policy``, or stop), drives there (Move To Destination on a path planned
on the known map, with Collision Avoidance on limit cycles for the paper's policies and the
evader, :func:`_navigate`; the baselines global-max and local-max keep the platform's
re-planning round obstructing robots, :func:`_obstacles`), gates the command through the
safety rules and emits the messages for the team.

Decentralised: every pursuer folds the same camera frames (its own one tick late, with its
teammates' that arrive then, so in lock-step all beliefs are identical) and decides the team's
targets from the poses the team published, then takes its own.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.config import Config
from agent.coordination import evasion, policies
from agent.coordination.policies import Decision
from agent.estimation import belief as bel
from agent.estimation import map_merge
from agent.estimation.belief import Belief, BeliefGrid, Frame
from agent.estimation.localization import SlamLocalizer, localize, mask_robots, start_localizer
from agent.estimation.occupancy import LogOddsGrid, occupied_255
from agent.maps.grid import OccupancyGrid
from agent.navigation import limit_cycle, safety
from agent.navigation.follow import (
    FollowerConfig,
    PlanningGrid,
    Point,
    build_planning_grid,
    carrot_index,
    drive_to,
)
from agent.navigation.limit_cycle import Avoidance, Mover
from agent.protocol.messages import EvaderReport, GameOver, MapUpdate, Message, RobotState
from agent.types import (
    DetectionSet,
    LaserScan,
    Odometry,
    Pose2,
    RobotId,
    Role,
    wrap_angle,
)
from agent.viz.events import VizGrid, VizItem, VizLines, VizPoints, VizText

PEER_STALE_S = 3.0  # a peer not heard from for this long is left out of decisions
WAYPOINT_REACHED_M = 1.0
DECIDE_S = 1.0  # team decisions while tracking, on multiples of this time (s)
SEARCH_DECIDE_S = 2.0  # ... and while searching
VELOCITY_FRESH_S = 1.0  # the evader velocity estimate is used this long after a detection
PAPER_NAVIGATION = ("improved-global-max", "assigned-global-max")
CYCLE_MARGIN_M = 0.25  # pursuer cycle radius = two robot radii + this
INFLUENCE_M = 1.5  # robots farther than the cycle radius + this are not avoided
EVADER_CYCLE_MARGIN_M = 0.5  # the evader's cycle radius r = r_s + this (r > r_s, section III.C)
STATIC_RANGE_M = 1.5  # unmapped laser returns nearer than this can be static obstacles
UNMAPPED_CLEARANCE_M = 0.3  # ... when this far from any mapped wall
PROBE_M = 0.6  # the cycle's flow must stay on traversable cells this far ahead
BLOCKED_TURN_RADPS = 0.6
MIN_LOOKAHEAD_M = 0.3
BODY_MARGIN_M = 0.03
GIVE_WAY_MARGIN_M = 0.12
GIVE_WAY_LINE_M = 0.6
BELIEF_VIZ_TICKS = 10
ROLE_VIZ_TICKS = 5
STRAIGHT_M = 6.0
MAP_PERIOD_S = 2.0  # a pursuer shares its SLAM map this often (whole map, compressed)
MAP_VIZ_TICKS = 20
LOCALIZATIONS = ("truth", "odometry", "slam")


@dataclass(frozen=True, slots=True)
class AgentContext:
    """What does not change during a game: config, the known map and what is built from it."""

    me: RobotId
    config: Config
    grid: OccupancyGrid
    planner: PlanningGrid
    cells: BeliefGrid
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
    """Precompute the planning graph and the belief cells (once per game, ~0.1 s)."""
    if localization not in LOCALIZATIONS:
        raise ValueError(f"localization must be one of {', '.join(LOCALIZATIONS)}, got {localization!r}")
    g = config.game
    planner = build_planning_grid(
        grid,
        config.robot.radius_m,
        g.clearance_margin_m,
        g.planning_resolution_m,
        seeds=seeds or [(start_pose.x_m, start_pose.y_m)],
    )
    cells = bel.build_belief_grid(grid, planner, g.evader_speed_mps)
    return AgentContext(me, config, grid, planner, cells, start_pose, localization, seed)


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
    replaces (never mutates) the dicts, tuples and arrays inside.
    ``belief`` is the team's evader belief (pursuers only); ``pending`` this pursuer's own
    camera frames, folded on the next tick together with the teammates'; ``decision`` the
    last team decision of the pursuit policy (made at ``decided_s``, its targets last moved
    with the belief of ``decision_stamp_s``); ``avoidance`` the active limit cycle, if any;
    ``published`` the state this robot last told the team (what its teammates decide from);
    ``fresh`` the peers heard from recently (refreshed every tick); ``front_clearance_m`` and
    ``front_side`` (+1 left, -1 right) where the laser's nearest return ahead limits the way.
    ``localizer`` is the SLAM filter and map (``--localization slam``), ``peer_maps`` the
    latest map each teammate shared and ``map_sent_s`` when this robot last shared its own.
    """

    ctx: AgentContext
    tick: int = 0
    pose: Pose2 | None = None
    v_mps: float = 0.0
    w_radps: float = 0.0
    phase: str = "search"
    peers: dict[RobotId, RobotState] = field(default_factory=dict)
    peer_seen_s: dict[RobotId, float] = field(default_factory=dict)
    fresh: tuple[RobotState, ...] = ()
    lost: frozenset[RobotId] = frozenset()
    sighting: Sighting | None = None
    belief: Belief | None = None
    pending: tuple[Frame, ...] = ()
    decision: Decision | None = None
    decided_s: float = -math.inf
    decision_stamp_s: float = -math.inf
    goal: Point | None = None
    goal_s: float = -math.inf
    path: tuple[Point, ...] = ()
    path_goal: Point | None = None
    path_stamp_s: float = -math.inf
    n_avoiding: int = 0
    avoidance: Avoidance | None = None
    front_clearance_m: float = math.inf
    front_side: float = 0.0
    unmapped: Point | None = None
    game_over: GameOver | None = None
    camera_pan_rad: float = 0.0
    published: RobotState | None = None
    localizer: SlamLocalizer | None = None
    peer_maps: dict[RobotId, MapUpdate] = field(default_factory=dict)
    map_sent_s: float = -math.inf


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
    """A fresh agent; pursuers start from the uniform belief (nothing known)."""
    state = AgentState(ctx=ctx)
    if ctx.me.role is Role.PURSUER:
        state.belief = bel.uniform(ctx.cells)
    if ctx.localization == "slam":
        state.localizer = start_localizer(ctx.start_pose)
    return state


def step(state: AgentState, inputs: Inputs, now: float) -> tuple[AgentState, Outputs]:
    """Advance the agent by one tick at time ``now`` (s, the agent's clock)."""
    before = state
    state = copy.copy(state)
    ctx = state.ctx
    log: list[tuple[str, str]] = []
    publish: list[Message] = []
    state = _fold_pose(state, inputs.odometry, inputs.scans)
    state = _fold_scans(state, inputs.scans)
    state, frames = _fold_messages(state, inputs.messages, now, log)
    state = _fold_lost(state, inputs.peers_lost, log)
    state, reports = _fold_detections(state, inputs.detections)
    publish.extend(reports)
    if state.belief is not None:
        state.belief = bel.fold(ctx.cells, state.belief, [*state.pending, *frames])
        state.pending = tuple(_frame(r, ctx.cells) for r in reports)
    for fault in inputs.faults:
        log.append(("WARN", f"driver fault: {fault}"))
    state.tick += 1
    state.fresh = _fresh_peers(state, now)

    if state.pose is None:
        return state, Outputs((0.0, 0.0), tuple(publish), log=tuple(log))

    if state.game_over is None:
        over = _check_capture(state, now)
        if over is not None:
            publish.append(over)
            log.append(("INFO", f"capture announced: {over.captured_by} at d={over.distance_m:.2f} m"))
            state.game_over = over

    if state.game_over is not None:
        state.phase, state.path, state.goal, state.avoidance = "stopped", (), None, None
        v, w = 0.0, 0.0
    elif ctx.me.role is Role.PURSUER:
        state, (v, w) = _pursuer_decide(state, now)
    else:
        state, (v, w) = _evader_decide(state, now)

    if state.game_over is None:
        assert state.pose is not None
        avoiding = state.avoidance.obstacle if state.avoidance is not None else None
        v, w = safety.gate(
            v,
            w,
            pose=state.pose,
            me=ctx.me,
            peers=list(state.fresh),
            front_clearance_m=state.front_clearance_m,
            limits=ctx.config.robot,
            faults=bool(inputs.faults),
            avoiding=avoiding,
        )
    state.v_mps, state.w_radps = v, w
    state.camera_pan_rad = _camera_pan(state, now)
    own = _own_state(state, now)
    state.published = own
    publish.append(own)
    if _map_due(state, now):
        assert state.localizer is not None
        publish.append(map_merge.to_update(state.localizer.grid, ctx.me, now))
        state.map_sent_s = now
    return state, Outputs(
        (v, w), tuple(publish), state.camera_pan_rad, _viz(state, before), tuple(log)
    )


# ---------------------------------------------------------------- input folding


def _fold_pose(
    state: AgentState, odom: tuple[Odometry, ...], scans: tuple[LaserScan, ...]
) -> AgentState:
    """The pose in the team frame: SLAM (odometry and the newest scan into the filter),
    ground truth where the simulator gives it, or odometry composed on the start pose."""
    ctx = state.ctx
    if state.localizer is not None:
        seed = (ctx.seed, 1 if ctx.me.role is Role.PURSUER else 0, ctx.me.number)
        if scans and state.pose is not None:
            # pursuers know their teammates and where they last saw the evader; the evader
            # knows the pursuers (it plays against their shared poses)
            others = [
                (p.pose.x_m, p.pose.y_m)
                for r, p in state.peers.items()
                if r.role is Role.PURSUER
            ]
            if state.sighting is not None:
                others.append(state.sighting.position)
            scans = (mask_robots(scans[-1], state.pose, others, ctx.config.robot.radius_m),)
        state.localizer, pose = localize(state.localizer, odom, scans, seed)
        if pose is not None:
            state.pose = pose
        return state
    if not odom:
        return state
    last = odom[-1]
    if ctx.localization == "truth" and last.truth is not None:
        state.pose = last.truth
    else:
        state.pose = ctx.start_pose.compose(last.pose)
    return state


def _map_due(state: AgentState, now: float) -> bool:
    """Pursuers share their SLAM map every :data:`MAP_PERIOD_S` once it holds a scan."""
    loc = state.localizer
    return (
        loc is not None
        and loc.scans > 0
        and state.ctx.me.role is Role.PURSUER
        and now - state.map_sent_s >= MAP_PERIOD_S
    )


def team_map(state: AgentState) -> LogOddsGrid | None:
    """This robot's SLAM map merged with the latest maps its teammates shared (None without
    SLAM)."""
    if state.localizer is None:
        return None
    grids = [state.localizer.grid, *(map_merge.from_update(m) for _, m in sorted(state.peer_maps.items()))]
    return map_merge.merge(grids, state.localizer.grid_config)


def _fold_scans(state: AgentState, scans: tuple[LaserScan, ...]) -> AgentState:
    """Free distance straight ahead: how far the centre can drive straight before the body
    (radius + :data:`BODY_MARGIN_M`) touches a laser return, plus the radius (so a return dead
    ahead reads its own distance, and one beside the body's sweep does not stop the robot in
    a narrow door); and the nearest return within :data:`STATIC_RANGE_M` that the known map
    does not explain (pursuers under the paper's policies: an unmapped obstacle, or a robot;
    :func:`_static_obstacle` drops those near known robots)."""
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
    radius = state.ctx.config.robot.radius_m
    body = radius + BODY_MARGIN_M
    band = (x > 0.0) & (np.abs(y) < body)
    travel = x[band] - np.sqrt(body * body - y[band] ** 2)
    if len(travel):
        k = int(np.argmin(travel))
        state.front_clearance_m = float(travel[k]) + radius
        state.front_side = 1.0 if y[band][k] >= 0.0 else -1.0
    else:
        state.front_clearance_m = math.inf
    state.unmapped = None
    if state.ctx.me.role is not Role.PURSUER or not _uses_cycles(state.ctx):
        return state  # only the paper's pursuers go round static obstacles on limit cycles
    # only what lies ahead within reach of a limit cycle can obstruct the way
    near = np.flatnonzero((x > 0.0) & (x < STATIC_RANGE_M) & (np.abs(y) < radius + CYCLE_MARGIN_M))
    if state.pose is not None and len(near):
        p, planner = state.pose, state.ctx.planner
        c, sn = math.cos(p.theta_rad), math.sin(p.theta_rad)
        wx = p.x_m + c * x[near] - sn * y[near]
        wy = p.y_m + sn * x[near] + c * y[near]
        h, w = planner.shape
        row = np.clip(((wy - planner.origin_y_m) / planner.resolution_m).astype(np.intp), 0, h - 1)
        col = np.clip(((wx - planner.origin_x_m) / planner.resolution_m).astype(np.intp), 0, w - 1)
        odd = np.flatnonzero(planner.clearance[row, col] > UNMAPPED_CLEARANCE_M)
        if len(odd):
            k = odd[np.argmin(r[near][odd])]
            state.unmapped = (float(wx[k]), float(wy[k]))
    return state


def _uses_cycles(ctx: AgentContext) -> bool:
    """Whether this robot navigates with the paper's limit cycles (the evader, and pursuers
    under the paper's policies; the baselines keep the platform's re-planning)."""
    return ctx.me.role is Role.EVADER or ctx.config.game.policy in PAPER_NAVIGATION


def _frame(r: EvaderReport, cells: BeliefGrid) -> Frame:
    """A report as belief evidence; its cast footprint is used when cast on the same cells."""
    o = r.observer
    seen = None
    if r.seen and r.cells_id == cells.fingerprint:
        seen = np.frombuffer(r.seen, dtype="<u4").astype(np.int64)
        if seen.max() >= cells.n_nodes:
            seen = None
    return Frame(
        r.stamp_s, (o.x_m, o.y_m, o.theta_rad), r.pan_rad, r.fov_rad, r.range_m, r.position, r.covariance,
        seen,
    )


def _fold_messages(
    state: AgentState, msgs: tuple[Message, ...], now: float, log: list[tuple[str, str]]
) -> tuple[AgentState, list[Frame]]:
    if not msgs:
        return state, []
    peers, seen = dict(state.peers), dict(state.peer_seen_s)
    sighting, over, lost = state.sighting, state.game_over, state.lost
    maps = state.peer_maps
    frames: list[Frame] = []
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
            frames.append(_frame(m, state.ctx.cells))
            if m.position is not None and (sighting is None or m.stamp_s > sighting.stamp_s):
                sighting = Sighting(m.position, m.stamp_s, m.sender, m.covariance)
        elif isinstance(m, MapUpdate):
            if m.sender.role is state.ctx.me.role and m.sender.role is Role.PURSUER:
                maps = {**maps, m.sender: m}
        elif isinstance(m, GameOver) and over is None:
            over = m
            log.append(("INFO", f"game over ({m.reason}) announced by {m.sender}"))
    state.peers, state.peer_seen_s, state.lost, state.peer_maps = peers, seen, lost, maps
    state.sighting, state.game_over = sighting, over
    return state, frames


def _fold_lost(
    state: AgentState, lost: tuple[RobotId, ...], log: list[tuple[str, str]]
) -> AgentState:
    if not lost:
        return state
    peers = {k: v for k, v in state.peers.items() if k not in lost}
    seen = {k: v for k, v in state.peer_seen_s.items() if k not in lost}
    for r in lost:  # after the game's end, peers leaving is expected
        if state.game_over is None:
            log.append(("WARN", f"peer {r} lost; the team decides without it"))
        else:
            log.append(("INFO", f"peer {r} left after the game's end"))
    state.peers, state.peer_seen_s = peers, seen
    state.lost = state.lost | frozenset(lost)
    return state


def _fold_detections(
    state: AgentState, sets: tuple[DetectionSet, ...]
) -> tuple[AgentState, list[EvaderReport]]:
    if not sets or state.pose is None or state.ctx.me.role is not Role.PURSUER:
        return state, []
    reports: list[EvaderReport] = []
    sighting = state.sighting
    pose = state.pose
    min_conf = state.ctx.config.game.min_detection_confidence
    for ds in sets:
        sure = [d for d in ds.detections if d.confidence >= min_conf]
        best = max(sure, key=lambda d: d.confidence, default=None)
        pos: Point | None = None
        cov: tuple[float, float, float, float] | None = None
        if best is not None and best.range_m is not None:
            bearing = pose.theta_rad + best.bearing_rad
            c, s = math.cos(bearing), math.sin(bearing)
            pos = (pose.x_m + best.range_m * c, pose.y_m + best.range_m * s)
            # polar -> Cartesian covariance (range along c,s; bearing across)
            sr2, sb2 = best.sigma_range_m**2, (best.range_m * best.sigma_bearing_rad) ** 2
            cxy = c * s * (sr2 - sb2)
            cov = (c * c * sr2 + s * s * sb2, cxy, cxy, s * s * sr2 + c * c * sb2)
            if sighting is None or ds.stamp_s >= sighting.stamp_s:
                sighting = Sighting(pos, ds.stamp_s, state.ctx.me, cov)
        seen = b""
        if pos is None:  # cast the footprint once, for the whole team
            cells = state.ctx.cells
            heading = pose.theta_rad + ds.camera_pan_rad
            nodes = bel.footprint(cells, pose.x_m, pose.y_m, heading, ds.fov_rad, ds.max_range_m)
            seen = nodes.astype("<u4").tobytes()
        reports.append(
            EvaderReport(
                state.ctx.me, ds.stamp_s, pose, pos, cov, ds.camera_pan_rad, ds.fov_rad, ds.max_range_m,
                seen, state.ctx.cells.fingerprint if pos is None else 0,
            )
        )
    state.sighting = sighting
    return state, reports


# ---------------------------------------------------------------- decisions


def _fresh_peers(state: AgentState, now: float) -> tuple[RobotState, ...]:
    """The peers heard from within :data:`PEER_STALE_S`, in id order."""
    return tuple(
        p for r, p in sorted(state.peers.items())
        if now - state.peer_seen_s.get(r, -math.inf) < PEER_STALE_S
    )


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
    for p in state.fresh:
        if p.sender.role is Role.PURSUER and now - p.stamp_s <= 0.5:
            d = math.dist(here, (p.pose.x_m, p.pose.y_m))
            if d <= r_s:
                return GameOver(me, now, "capture", p.sender, d)
    return None


def _team(state: AgentState) -> dict[RobotId, Point]:
    """The pursuers' positions as the team shared them last tick (this robot's own
    published pose, its current one on the first tick), the input every pursuer decides on."""
    assert state.pose is not None
    mine = state.published.pose if state.published is not None else state.pose
    team = {state.ctx.me: (mine.x_m, mine.y_m)}
    for p in state.fresh:
        if p.sender.role is Role.PURSUER:
            team[p.sender] = (p.pose.x_m, p.pose.y_m)
    return team


def _pursuer_decide(state: AgentState, now: float) -> tuple[AgentState, tuple[float, float]]:
    ctx, pose, belief = state.ctx, state.pose, state.belief
    assert pose is not None and belief is not None
    g = ctx.config.game
    tracking = belief.detected_s >= now - g.sighting_timeout_s
    team = _team(state)
    prev = state.decision
    period = DECIDE_S if tracking else SEARCH_DECIDE_S
    due = (
        prev is None
        or prev.tracking != tracking
        or set(prev.targets) != ({ctx.me} if g.policy == "local-max" else set(team))
        or math.floor(now / period) != math.floor(state.decided_s / period)
    )
    if due:
        predicted = bel.predict(ctx.cells, belief.p, now + g.period_s - belief.stamp_s)
        state.decision = policies.decide(
            g, ctx.cells, predicted, team, ctx.me,
            tracking=tracking, velocity=_velocity(belief, now), previous=prev, heading_rad=pose.theta_rad,
        )
        state.decided_s = now
    elif tracking and belief.stamp_s != state.decision_stamp_s:
        # a new camera frame: the symmetric random walk does not move the belief's mode, so
        # q* comes from the posterior
        assert prev is not None
        state.decision = policies.follow(prev, ctx.cells, belief.p, team, g, _velocity(belief, now))
    state.decision_stamp_s = belief.stamp_s
    assert state.decision is not None
    goal = state.decision.targets[ctx.me]
    state.phase = "pursue" if tracking else "search"
    speed = g.pursuer_speed_mps
    replan_s = 2.0 if tracking else 5.0
    if _uses_cycles(ctx):
        movers = [_mover(p) for p in state.fresh if p.sender.role is Role.PURSUER]
        radius = 2.0 * ctx.config.robot.radius_m + CYCLE_MARGIN_M
        return _navigate(state, goal, now, speed, replan_s, movers, radius, yield_always=False)
    return _go(state, goal, now, speed, replan_s, _obstacles(state, goal, now))


def _velocity(belief: Belief, now: float) -> Point:
    """The evader's estimated velocity while its last detection is recent, else zero (m/s)."""
    return belief.velocity if now - belief.detected_s < VELOCITY_FRESH_S else (0.0, 0.0)


def _evader_decide(state: AgentState, now: float) -> tuple[AgentState, tuple[float, float]]:
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    g = ctx.config.game
    here = (pose.x_m, pose.y_m)
    policy = g.evader_policy
    if policy == "static":
        state.phase, state.goal, state.path = "idle", None, ()
        return state, (0.0, 0.0)
    if policy == "random":
        goal = state.goal
        if goal is None or math.dist(here, goal) < WAYPOINT_REACHED_M:
            rng = np.random.default_rng([ctx.seed, ctx.me.number, state.tick])
            goal = evasion.random_target(ctx.cells, rng)
        state.phase = "wander"
        return _go(state, goal, now, 0.6 * g.evader_speed_mps, 5.0, ())
    pursuers = [p for p in state.fresh if p.sender.role is Role.PURSUER]
    hunters = [(p.pose.x_m, p.pose.y_m) for p in pursuers]
    near = min((math.dist(here, h) for h in hunters), default=math.inf)
    ratio = g.evader_speed_mps / g.pursuer_speed_mps
    speed = g.evader_speed_mps
    if policy == "smart" or near < g.danger_distance_m:
        phase, every = "flee", 1.0
    else:
        phase, every, speed = "hide", 3.0, 0.6 * g.evader_speed_mps
    goal = state.goal
    if goal is None or state.phase != phase or now - state.goal_s >= every:
        if policy == "smart":
            goal = evasion.smart_target(ctx.cells, here, hunters, ratio, ctx.config.sim.camera_range_m)
        else:
            goal = evasion.flee_target(ctx.cells, here, hunters, ratio)
        state.goal_s = now
    state.phase = phase
    radius = g.capture_radius_m + EVADER_CYCLE_MARGIN_M
    return _navigate(state, goal, now, speed, 3.0, [_mover(p) for p in pursuers], radius, yield_always=True)


def _mover(p: RobotState) -> Mover:
    c, s = math.cos(p.pose.theta_rad), math.sin(p.pose.theta_rad)
    return Mover(p.sender, (p.pose.x_m, p.pose.y_m), (p.v_mps * c, p.v_mps * s), p.target, p.avoiding)


# ---------------------------------------------------------------- navigation


def _go(
    state: AgentState,
    goal: Point,
    now: float,
    speed: float,
    replan_s: float,
    discs: tuple[tuple[float, float, float], ...] | list[tuple[float, float, float]],
    stop_at_m: float = 0.0,
) -> tuple[AgentState, tuple[float, float]]:
    """Move To Destination: straight when the goal is near (:data:`STRAIGHT_M`) and the
    segment is clear, else along a path planned on the inflated map that goes round ``discs``
    (x, y, radius in m)."""
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    here = (pose.x_m, pose.y_m)
    planner = ctx.planner
    path = state.path
    if (
        math.dist(here, goal) < STRAIGHT_M
        and planner.segment_clear(here, goal)
        and not any(_near_segment((x, y), here, goal, r) for x, y, r in discs)
    ):
        path, stamp, pgoal = (goal,), now, goal
    elif (
        not path
        or state.path_goal is None
        or math.dist(state.path_goal, goal) > max(0.5, 0.25 * math.dist(here, goal))
        or now - state.path_stamp_s > (min(replan_s, 2.0) if discs else replan_s)
        or len(discs) != state.n_avoiding
    ):
        path, stamp, pgoal = planner.plan(here, goal, tuple(discs)), now, goal
    else:
        stamp, pgoal = state.path_stamp_s, state.path_goal
    state.n_avoiding = len(discs)
    if not path:
        state.goal, state.path, state.path_goal, state.path_stamp_s = goal, path, pgoal, stamp
        return state, (0.0, 0.0)
    # look ahead no farther than the walls are away, so the carrot never cuts a corner of a
    # narrow passage
    lookahead = min(ctx.follower.lookahead_m, max(MIN_LOOKAHEAD_M, planner.clearance_at(*here)))
    closest, k = carrot_index(path, pose, lookahead)
    target = path[k]
    if closest:  # drop the points already passed (the follower's work stays small)
        path = path[closest:]
    state.goal, state.path, state.path_goal, state.path_stamp_s = goal, path, pgoal, stamp
    v, w = drive_to(pose, target, speed, ctx.config.robot.max_w_radps, ctx.follower, stop_at_m)
    if v > 0.0 and state.front_clearance_m < safety.STOP_CLEARANCE_M + 0.05:
        # blocked ahead (a corner of a narrow passage): turn away from the return on the spot
        # instead of pushing on; the follower turns back toward the way once it is clear
        v, w = 0.0, -BLOCKED_TURN_RADPS * state.front_side
    return state, (v, w)


def _way_ahead(state: AgentState, here: Point, distance_m: float) -> Point:
    """The point ``distance_m`` along the current path (its end if shorter)."""
    left = distance_m
    prev = here
    for q in state.path:
        seg = math.dist(prev, q)
        if seg >= left:
            t = left / seg
            return prev[0] + t * (q[0] - prev[0]), prev[1] + t * (q[1] - prev[1])
        left -= seg
        prev = q
    return prev


def _navigate(
    state: AgentState,
    goal: Point,
    now: float,
    speed: float,
    replan_s: float,
    movers: list[Mover],
    radius_m: float,
    yield_always: bool,
) -> tuple[AgentState, tuple[float, float]]:
    """The paper's navigation: Move To Destination on the planned path, switching to
    Collision Avoidance on a limit cycle around a robot that obstructs the way (the dynamic
    role rule of :func:`limit_cycle.must_avoid`; ``yield_always``: this robot gives way to
    every one, as the evader does) or around an unmapped obstacle seen by the laser.

    The cycle's direction comes from eq. (16)-(17) at the start of the avoidance and is kept
    until it ends (hysteresis); the avoidance ends once the obstacle is passed
    (:func:`limit_cycle.passed`) or out of reach. Where walls leave no room for the cycle (the
    flow points into a non-traversable cell within :data:`PROBE_M`), the robot keeps its role
    but instead plans round a standing obstacle, or steps aside for a moving one and waits
    (:func:`_give_way`; ours). A pursuer plans round the robots standing aside for it. The
    evader plans round the pursuers within 5 m and takes the cycle where there is room."""
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    here = (pose.x_m, pose.y_m)
    if yield_always:
        discs = [(*m.position, radius_m) for m in movers if math.dist(here, m.position) < 5.0]
    else:  # plan round the robots standing aside for me (giving way, they are static obstacles)
        wide = 2.0 * ctx.config.robot.radius_m + GIVE_WAY_MARGIN_M
        discs = [
            (*m.position, wide) for m in movers
            if m.avoiding == ctx.me and math.hypot(*m.velocity) < 0.05 and math.dist(here, m.position) < 3.0
        ]
    way = _way_ahead(state, here, 2.0) if state.path else goal
    dx, dy = way[0] - here[0], way[1] - here[1]
    norm = math.hypot(dx, dy)
    vel = (speed * dx / norm, speed * dy / norm) if norm > 1e-6 else (0.0, 0.0)
    cur = state.avoidance
    me = Mover(ctx.me, here, vel, goal, cur.obstacle if cur is not None else None)
    best: tuple[float, Mover | None, Point, Point, float] | None = None
    for m in movers:
        d = math.dist(here, m.position)
        if d > radius_m + INFLUENCE_M:
            continue
        keep = (
            cur is not None
            and cur.obstacle == m.rid
            and not limit_cycle.passed(here, way, m.position, radius_m)
            and (yield_always or m.avoiding != ctx.me or limit_cycle.yields(me, m))
        )
        if yield_always:
            hit = limit_cycle.obstructs(here, vel, m.position, m.velocity, radius_m)
        else:
            hit = limit_cycle.must_avoid(me, m, radius_m)
        if (keep or hit) and (best is None or d < best[0]):
            best = (d, m, m.position, m.velocity, radius_m)
    static = _static_obstacle(state)
    if static is not None:
        r_static = ctx.config.robot.radius_m + CYCLE_MARGIN_M
        d = math.dist(here, static)
        keep = cur is not None and cur.obstacle is None
        keep = keep and not limit_cycle.passed(here, way, static, r_static)
        hit = limit_cycle.obstructs(here, vel, static, (0.0, 0.0), r_static)
        if (keep or hit) and (best is None or d < best[0]):
            best = (d, None, static, (0.0, 0.0), r_static)
    if best is None:
        state.avoidance = None
        return _go(state, goal, now, speed, replan_s, discs)
    _, other, centre, cvel, radius = best
    rid = other.rid if other is not None else None
    if cur is not None and cur.obstacle == rid:
        sigma, since, spot = cur.sigma, cur.since_s, cur.spot
    else:
        sigma, since, spot = limit_cycle.choose_sigma(limit_cycle.rho(here, way, centre)), now, None
    state.avoidance = Avoidance(rid, centre, sigma, radius, since, spot)
    state.goal = goal
    heading = limit_cycle.heading(here, centre, cvel, sigma, radius, speed)
    probe = (here[0] + PROBE_M * math.cos(heading), here[1] + PROBE_M * math.sin(heading))
    if spot is None and ctx.planner.segment_clear(here, probe):
        return state, limit_cycle.control(
            pose, centre, cvel, sigma, radius, speed, ctx.config.robot.max_w_radps, ctx.follower.k_heading
        )
    if yield_always:
        return _go(state, goal, now, speed, replan_s, discs)
    if other is None or math.hypot(*cvel) < 0.05:
        return _go(state, goal, now, speed, replan_s, [(*centre, radius)])
    return _give_way(state, other, speed)


def _give_way(state: AgentState, keeper: Mover, speed: float) -> tuple[AgentState, tuple[float, float]]:
    """No room for the limit cycle round a moving robot (a corridor, a door): step aside to the
    nearest spot clear of its way and wait there until it has passed (ours)."""
    ctx, pose, a = state.ctx, state.pose, state.avoidance
    assert pose is not None and a is not None
    here = (pose.x_m, pose.y_m)
    planner = ctx.planner
    spot = a.spot
    if spot is None:
        spot = here
        spots = limit_cycle.give_way_spot(planner.node_x_m, planner.node_y_m, here, keeper, GIVE_WAY_LINE_M)
        for i in spots[:20]:
            p = (float(planner.node_x_m[i]), float(planner.node_y_m[i]))
            if planner.segment_clear(here, p):
                spot = p
                break
        state.avoidance = replace(a, spot=spot)
    if math.dist(here, spot) < 0.15:
        return state, (0.0, 0.0)
    return state, drive_to(pose, spot, speed, ctx.config.robot.max_w_radps, ctx.follower, stop_at_m=0.05)


def _static_obstacle(state: AgentState) -> Point | None:
    """The laser's unmapped return, unless it is a known robot (a teammate's shared pose, or
    the evader estimate: pursuers close in on it, they do not go round it)."""
    p = state.unmapped
    if p is None:
        return None
    near = [(q.pose.x_m, q.pose.y_m) for q in state.peers.values()]
    if state.decision is not None and state.decision.evader is not None:
        near.append(state.decision.evader)
    reach = state.ctx.config.robot.radius_m + 0.35
    if any(math.dist(p, q) < reach for q in near):
        return None
    return p


def _near_segment(p: Point, a: Point, b: Point, radius_m: float) -> bool:
    """True when point ``p`` lies within ``radius_m`` of segment a-b."""
    ax, ay, bx, by = a[0], a[1], b[0], b[1]
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0.0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (ay + t * dy)) < radius_m


def _obstacles(state: AgentState, goal: Point, now: float) -> list[tuple[float, float, float]]:
    """Robots this pursuer plans around (x, y, radius in m): the platform's navigation, used
    by the baseline policies (global-max, local-max).

    An approximation of the paper's role rule (section III.B.3) by re-planning: when P_i
    obstructs P_j's way, P_j plans round it and P_i keeps its course. Obstruction = lying
    within two radii plus a margin of the next 3 m of the way, now or 1 s ahead at the shared
    velocity; when each obstructs the other, the lower id keeps its course.
    """
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    here = (pose.x_m, pose.y_m)
    r = ctx.config.robot.radius_m
    reach = 2.0 * r + 0.1
    way = (here, *state.path) if state.path else (here, goal)
    discs: list[tuple[float, float, float]] = []
    for p in state.fresh:
        if p.sender.role is not Role.PURSUER:
            continue
        there = (p.pose.x_m, p.pose.y_m)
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
    """Pan toward the evader estimate while pursuing, otherwise sweep ±60° with an 8 s period."""
    pose = state.pose
    target: Point | None = None
    if state.phase == "pursue":
        d = state.decision
        target = d.evader if d is not None and d.evader is not None else None
        s = state.sighting
        if s is not None and (target is None or now - s.stamp_s < 1.0):
            target = s.position
    if pose is not None and target is not None:
        b = math.atan2(target[1] - pose.y_m, target[0] - pose.x_m)
        return max(-1.5, min(1.5, wrap_angle(b - pose.theta_rad)))
    return math.radians(60.0) * math.sin(2.0 * math.pi * now / 8.0)


def _own_state(state: AgentState, now: float) -> RobotState:
    assert state.pose is not None
    avoiding = state.avoidance.obstacle if state.avoidance is not None else None
    return RobotState(
        state.ctx.me, now, state.pose, state.v_mps, state.w_radps, state.phase, state.goal, avoiding
    )


def _circle(centre: Point, radius_m: float, n: int = 32) -> tuple[Point, ...]:
    return tuple(
        (centre[0] + radius_m * math.cos(a), centre[1] + radius_m * math.sin(a))
        for a in (2.0 * math.pi * k / n for k in range(n + 1))
    )


def _viz(state: AgentState, before: AgentState) -> tuple[VizItem, ...]:
    """What changed since the tick before: path, goal, the active limit cycle, the team's
    targets and capture points (on a new decision, else at most every :data:`ROLE_VIZ_TICKS`
    ticks); the role label every :data:`ROLE_VIZ_TICKS` ticks and (pursuers) the belief map
    every :data:`BELIEF_VIZ_TICKS` ticks."""
    me = state.ctx.me
    base = f"world/agents/{me.role.value}{me.number}"
    items: list[VizItem] = []
    pose = state.pose
    if pose is not None and state.path is not before.path:
        strips = (((pose.x_m, pose.y_m), *state.path),) if state.path else ()
        items.append(VizLines(f"{base}/path", strips, (80, 160, 255)))
    if state.goal != before.goal or state.phase != before.phase:
        goal = (state.goal,) if state.goal is not None else ()
        items.append(VizPoints(f"{base}/goal", goal, 0.12, (255, 200, 0), (state.phase,) * len(goal)))
    a, d = state.avoidance, state.decision
    if a != before.avoidance:
        colour = (255, 120, 0) if a is not None and a.sigma > 0 else (0, 200, 120)
        items.append(VizLines(f"{base}/limit_cycle", (_circle(a.centre, a.radius_m),) if a else (), colour))
    if pose is not None and (state.tick % ROLE_VIZ_TICKS == 1 or a != before.avoidance):
        role = d.roles.get(me, state.phase) if d is not None else state.phase
        label = f"{role}, avoiding {a.obstacle or 'an obstacle'}" if a is not None else role
        items.append(VizPoints(f"{base}/role", ((pose.x_m, pose.y_m),), 0.05, (255, 255, 255), (label,)))
    fresh_decision = state.decided_s != before.decided_s or state.tick % ROLE_VIZ_TICKS == 1
    if d is not None and d is not before.decision and fresh_decision:
        ids = sorted(d.targets)
        items.append(VizPoints(f"{base}/targets", tuple(d.targets[i] for i in ids), 0.15, (255, 140, 0),
                               tuple(f"{i} {d.roles.get(i, '')}" for i in ids)))
        items.append(VizPoints(f"{base}/capture_points", d.slots, 0.1, (255, 0, 200)))
        estimate = (d.evader,) if d.evader is not None else ()
        items.append(VizPoints(f"{base}/evader_estimate", estimate, 0.2, (255, 60, 60)))
    if state.belief is not None and state.tick % BELIEF_VIZ_TICKS == 1:
        items.append(_belief_image(state.ctx.cells, state.belief, f"{base}/belief"))
    if state.localizer is not None and state.tick % MAP_VIZ_TICKS == 1:
        merged = team_map(state)
        assert merged is not None
        items.append(_map_image(merged, f"{base}/slam_map"))
    if state.tick == 1:
        items.append(VizText("events", f"{me} started"))
    return tuple(items)


def _map_image(grid: LogOddsGrid, path: str) -> VizGrid:
    """Occupancy probability (0 free .. 255 occupied, unknown mid-grey)."""
    q = occupied_255(grid)
    h, w = q.shape
    return VizGrid(path, q.tobytes(), w, h, grid.resolution_m, grid.origin_x_m, grid.origin_y_m, 1.0,
                   "occupancy")


def _belief_image(cells: BeliefGrid, belief: Belief, path: str) -> VizGrid:
    img = bel.as_image(cells, belief.p)
    top = float(img.max())
    q = np.clip(img * (255.0 / top if top > 0.0 else 0.0), 0, 255).astype(np.uint8)
    h, w = cells.shape
    return VizGrid(path, q.tobytes(), w, h, cells.resolution_m, cells.origin_x_m, cells.origin_y_m, top)
