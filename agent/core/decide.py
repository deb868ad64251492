"""Deciding what to do this tick: capture, the pursuit policy, the evasion policy, the camera.

Pursuers decide the team's targets from the poses the team published (every pursuer the same
decision from the same inputs) and take their own; the evader picks its destination with its
evasion policy. Both then drive there with :mod:`agent.navigation.move`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from agent.config import EvaderPolicy, PursuitPolicy
from agent.coordination import evasion, policies, pursuit
from agent.core import evaders, track
from agent.core.fold import uses_cycles
from agent.core.state import AgentState
from agent.estimation import belief as bel
from agent.navigation import move
from agent.navigation.limit_cycle import Mover
from agent.navigation.move import Neighbour
from agent.protocol.messages import GameOver, RobotState
from agent.types import Phase, Point, RobotId, Role, wrap_angle

Command = tuple[float, float]


def check_capture(state: AgentState, now: float) -> GameOver | None:
    """The paper's capture criterion d <= r_s (:func:`pursuit.is_captured`), judged by whoever
    can: the pursuer from its own fresh detection, the evader from the pursuers' shared poses."""
    assert state.pose is not None
    ctx = state.ctx
    r_s = ctx.config.game.capture_radius_m
    within = ctx.team.capture_fresh_s
    me = ctx.me
    here = (state.pose.x_m, state.pose.y_m)
    if me.role is Role.PURSUER:
        for k in evaders.active(state):  # several evaders: each one not captured yet
            seen = evaders.estimate(state, k).seen_by(me, now, within)
            if seen is not None and pursuit.is_captured(seen, here, r_s):
                return GameOver(me, now, "capture", me, math.dist(here, seen), k)
        return None
    for p in state.peers.fresh:
        there = (p.pose.x_m, p.pose.y_m)
        fresh = p.sender.role is Role.PURSUER and now - p.stamp_s <= within
        if fresh and pursuit.is_captured(here, there, r_s):
            return GameOver(me, now, "capture", p.sender, math.dist(here, there), me.number)
    return None


def _team(state: AgentState) -> dict[RobotId, Point]:
    """The pursuers' positions as the team shared them last tick (this robot's own
    published pose, its current one on the first tick), the input every pursuer decides on."""
    assert state.pose is not None
    mine = state.published.pose if state.published is not None else state.pose
    team = {state.ctx.me: (mine.x_m, mine.y_m)}
    for p in state.peers.fresh:
        if p.sender.role is Role.PURSUER:
            team[p.sender] = (p.pose.x_m, p.pose.y_m)
    return team


def _velocity(state: AgentState, now: float) -> Point:
    """The evader's estimated velocity while its last detection is recent, else zero (m/s)."""
    est = state.evader
    fresh = now - est.detected_s < state.ctx.team.velocity_fresh_s
    return est.velocity if fresh else (0.0, 0.0)


def _mover(p: RobotState) -> Mover:
    c, s = math.cos(p.pose.theta_rad), math.sin(p.pose.theta_rad)
    return Mover(p.sender, (p.pose.x_m, p.pose.y_m), (p.v_mps * c, p.v_mps * s), p.target, p.avoiding)


def _known_robots(state: AgentState) -> list[Point]:
    """Where robots (and tracked bodies) are known to be: unmapped returns there are movers,
    not obstacles."""
    told = () if track.laser_sensing(state) else state.peers.states.values()
    near = [(q.pose.x_m, q.pose.y_m) for q in told]
    if state.decision is not None and state.decision.evader is not None:
        near.append(state.decision.evader)
    return near + track.bodies(state)


def pursuer(state: AgentState, now: float) -> tuple[AgentState, Command]:
    """The pursuit policy (``game.policy``) on the belief, re-decided on its period or when the
    tracking state or the team changes; then Move To Destination to this pursuer's target."""
    ctx, pose, belief = state.ctx, state.pose, state.belief
    assert pose is not None and belief is not None
    g, timing = ctx.config.game, ctx.team
    team = _team(state)
    if g.evaders > 1:  # several evaders: who hunts which (agent.coordination.several)
        state = evaders.decide(state, team, now)
        made = state.decision
        assert made is not None
        hunting = made.roles.get(ctx.me) in ("chaser", "interceptor")
        state = replace(state, phase=Phase.PURSUE if hunting else Phase.SEARCH)
        return _drive(state, made.targets[ctx.me], hunting, now)
    tracking = state.evader.detected_s >= now - g.sighting_timeout_s
    prev = state.decision
    period = timing.decide_s if tracking else timing.search_decide_s
    due = (
        prev is None
        or prev.tracking != tracking
        or set(prev.targets) != ({ctx.me} if g.policy == PursuitPolicy.LOCAL_MAX else set(team))
        or math.floor(now / period) != math.floor(state.decided_s / period)
    )
    decision, decided_s = prev, state.decided_s
    if due:
        predicted = bel.predict(state.world.cells, belief.p, now + g.period_s - belief.stamp_s)
        decision = policies.decide(
            g, state.world.cells, predicted, team, ctx.me,
            tracking=tracking, velocity=_velocity(state, now), previous=prev,
            heading_rad=pose.theta_rad, planner=state.world.planner,
        )
        decided_s = now
    elif tracking and belief.stamp_s != state.decision_stamp_s:
        # a new camera frame: the symmetric random walk does not move the belief's mode, so
        # q* comes from the posterior
        assert prev is not None
        decision = policies.follow(prev, state.world.cells, belief.p, team, g, _velocity(state, now))
    assert decision is not None
    state = replace(
        state, decision=decision, decided_s=decided_s, decision_stamp_s=belief.stamp_s,
        phase=Phase.PURSUE if tracking else Phase.SEARCH,
    )
    return _drive(state, decision.targets[ctx.me], tracking, now)


def _drive(state: AgentState, goal: Point, tracking: bool, now: float) -> tuple[AgentState, Command]:
    """Move To Destination to ``goal``: limit cycles under the paper's policies, else the
    platform's re-planning with give-way discs."""
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    g = ctx.config.game
    speed = g.pursuer_speed_mps
    replan_s = 2.0 if tracking else 5.0
    n = state.navigator
    if uses_cycles(ctx):
        movers = [_mover(p) for p in state.peers.fresh if p.sender.role is Role.PURSUER]
        movers += track.movers(state)  # people (and robots the team did not tell of) go round too
        radius = 2.0 * ctx.config.robot.radius_m + ctx.nav.cycle_margin_m
        nav, cmd = move.navigate(
            state.nav, n, pose, state.around, goal, now, speed, replan_s, movers, radius,
            yield_always=False, known=_known_robots(state),
        )
    else:
        others = [
            Neighbour(p.sender, p.pose, p.v_mps) for p in state.peers.fresh if p.sender.role is Role.PURSUER
        ]
        discs = move.baseline_discs(ctx.me, pose, state.nav.path, goal, others, ctx.config.robot.radius_m)
        nav, cmd = move.go(state.nav, n, pose, state.around, goal, now, speed, replan_s, discs)
    return replace(state, nav=nav), cmd


def evader(state: AgentState, now: float) -> tuple[AgentState, Command]:
    """The evasion policy (``game.evader_policy``): stay, wander, or hide and flee on limit
    cycles round the bodies its own laser tracks (``game.evader_sensing = "laser"``) or the
    pursuers' shared poses (``"team"``, and always for the smart evader's worst case)."""
    ctx, pose = state.ctx, state.pose
    assert pose is not None
    g = ctx.config.game
    here = (pose.x_m, pose.y_m)
    policy = g.evader_policy
    n = state.navigator
    if policy == EvaderPolicy.STATIC:
        return replace(state, phase=Phase.IDLE, nav=replace(state.nav, goal=None, path=())), (0.0, 0.0)
    if policy == EvaderPolicy.RANDOM:
        goal = state.nav.goal
        if goal is None or math.dist(here, goal) < ctx.team.waypoint_reached_m:
            rng = np.random.default_rng([ctx.seed, ctx.me.number, state.tick])
            goal = evasion.random_target(state.world.cells, rng)
        nav, cmd = move.go(state.nav, n, pose, state.around, goal, now, 0.6 * g.evader_speed_mps, 5.0, ())
        return replace(state, phase=Phase.WANDER, nav=nav), cmd
    if track.laser_sensing(state) and policy != EvaderPolicy.SMART:
        # what its own laser tracks: any body may be a pursuer
        movers = track.movers(state)
    else:  # the pursuers' shared states (the smart evader's worst case: omniscient)
        movers = [_mover(p) for p in state.peers.fresh if p.sender.role is Role.PURSUER]
    hunters = [m.position for m in movers]
    near = min((math.dist(here, h) for h in hunters), default=math.inf)
    ratio = g.evader_speed_mps / g.pursuer_speed_mps
    speed = g.evader_speed_mps
    if policy == EvaderPolicy.SMART or near < g.danger_distance_m:
        phase, every = Phase.FLEE, 1.0
    else:
        phase, every, speed = Phase.HIDE, 3.0, 0.6 * g.evader_speed_mps
    goal, goal_s = state.nav.goal, state.goal_s
    if goal is None or state.phase != phase or now - state.goal_s >= every:
        if policy == EvaderPolicy.SMART:
            cells = state.world.cells
            goal = evasion.smart_target(cells, here, hunters, ratio, ctx.config.sim.camera_range_m)
        else:
            goal = evasion.flee_target(state.world.cells, here, hunters, ratio)
        goal_s = now
    radius = g.capture_radius_m + ctx.nav.evader_cycle_margin_m
    nav, cmd = move.navigate(
        state.nav, n, pose, state.around, goal, now, speed, 3.0, movers, radius,
        yield_always=True, known=_known_robots(state),
    )
    return replace(state, phase=phase, goal_s=goal_s, nav=nav), cmd


def camera_pan(state: AgentState, now: float) -> float:
    """Pan toward the evader estimate while pursuing, otherwise sweep ±60° with an 8 s period
    (the one camera aim: drivers only execute it)."""
    pose = state.pose
    target: Point | None = None
    if state.phase == Phase.PURSUE:
        d = state.decision
        target = d.evader if d is not None and d.evader is not None else None
        s = evaders.estimate(state, evaders.hunted(state))  # the evader this pursuer hunts
        if s.position is not None and (target is None or now - s.stamp_s < 1.0):
            target = s.position
    if pose is not None and target is not None:
        b = math.atan2(target[1] - pose.y_m, target[0] - pose.x_m)
        return max(-1.5, min(1.5, wrap_angle(b - pose.theta_rad)))
    return math.radians(60.0) * math.sin(2.0 * math.pi * now / 8.0)
