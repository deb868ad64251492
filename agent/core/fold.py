"""Folding a tick's inputs into the agent state: pose, the way ahead, peers, detections.

Each function takes the state and returns a new one (plus what it produced: log lines, the
frames and reports for the belief); none mutates what it is given.
"""

from __future__ import annotations

import math
from dataclasses import replace

from agent.config import Localization, PursuitPolicy
from agent.core import mapping, track
from agent.core.state import AgentContext, AgentState, Peers
from agent.estimation import belief as bel
from agent.estimation import evader, map_merge
from agent.estimation.belief import Frame
from agent.estimation.localization import localize, mask_robots
from agent.estimation.occupancy import GridConfig, LogOddsGrid, integrate_scan
from agent.navigation.clearance import surroundings
from agent.protocol.messages import EvaderReport, GameOver, MapUpdate, Message, RobotState
from agent.types import DetectionSet, LaserScan, LogLevel, Odometry, Point, RobotId, Role

Log = list[tuple[LogLevel, str]]
PAPER_NAVIGATION = (PursuitPolicy.IMPROVED_GLOBAL_MAX, PursuitPolicy.ASSIGNED_GLOBAL_MAX)


def uses_cycles(ctx: AgentContext) -> bool:
    """Whether this robot navigates with the paper's limit cycles (the evader, and pursuers
    under the paper's policies; the baselines keep the platform's re-planning)."""
    return ctx.me.role is Role.EVADER or ctx.config.game.policy in PAPER_NAVIGATION


def fold_pose(state: AgentState, odom: tuple[Odometry, ...], scans: tuple[LaserScan, ...]) -> AgentState:
    """The pose in the team frame: SLAM (odometry and the newest scan into the filter),
    ground truth where the simulator gives it, or odometry composed on the start pose."""
    ctx = state.ctx
    if state.localizer is not None:
        seed = (ctx.seed, 1 if ctx.me.role is Role.PURSUER else 0, ctx.me.number)
        if scans and state.pose is not None:
            scans = (_masked(state, scans[-1]),)
        localizer, pose = localize(state.localizer, odom, scans, seed)
        return replace(state, localizer=localizer, pose=pose if pose is not None else state.pose)
    if not odom:
        return state
    last = odom[-1]
    if ctx.localization is Localization.TRUTH and last.truth is not None:
        return replace(state, pose=last.truth)
    return replace(state, pose=ctx.start_pose.compose(last.pose))


def _masked(state: AgentState, scan: LaserScan) -> LaserScan:
    """``scan`` with the returns of the robots this one knows of flagged (not the building):
    pursuers know their teammates and where they last saw the evader; the evader the
    pursuers' shared poses when it plays against them (``evader_sensing = "team"``); both the
    bodies they track walking."""
    assert state.pose is not None
    ctx = state.ctx
    others: list[Point] = []
    if ctx.me.role is Role.PURSUER or not track.laser_sensing(state):
        others = [(p.pose.x_m, p.pose.y_m) for r, p in state.peers.states.items() if r.role is Role.PURSUER]
    if state.evader.position is not None:
        others.append(state.evader.position)
    # bodies the tracker sees walking are not building (one standing still becomes part of it)
    others.extend(t.position for t in state.tracks.confirmed if t.speed_mps >= ctx.moving_mask_mps)
    return mask_robots(scan, state.pose, others, ctx.config.robot.radius_m)



def fold_map(state: AgentState, scans: tuple[LaserScan, ...]) -> AgentState:
    """Without SLAM, a pursuer still maps: the newest scan integrated at the pose it has
    (odometry or ground truth), known robots masked (SLAM's filter maps its own scans)."""
    if state.mapper is None or not scans or state.pose is None:
        return state
    grid = integrate_scan(state.mapper, _masked(state, scans[-1]), state.pose, GridConfig())
    return replace(state, mapper=grid, mapped_scans=state.mapped_scans + 1)


def map_sources(state: AgentState) -> tuple[object, ...]:
    """What the team map is made of now: this robot's scan count, each teammate's map stamp."""
    own = state.localizer.scans if state.localizer is not None else state.mapped_scans
    return (own, *((r, m.stamp_s) for r, m in sorted(state.peer_maps.items())))


def fold_known(state: AgentState, now: float) -> AgentState:
    """On a blank map, the planning graph and belief cells rebuilt from the team map (at most
    every ``rebuild_s``, when a map changed): the belief carried over, a search decision's
    cells remapped, the path re-planned at once."""
    ctx = state.ctx
    old = state.world
    if not ctx.blank or ctx.me.role is not Role.PURSUER or state.pose is None:
        return state
    if now - old.built_s < ctx.maps.rebuild_s:
        return state
    sources = map_sources(state)
    if sources == old.sources:
        return state
    merged = team_map(state)
    assert merged is not None
    seeds = [(state.pose.x_m, state.pose.y_m), *((p.pose.x_m, p.pose.y_m) for p in state.peers.fresh
                                                if p.sender.role is Role.PURSUER)]
    new = mapping.build(merged, ctx.config, seeds, now, sources, ctx.maps)
    belief = mapping.carry_belief(state.belief, old.cells, new.cells) if state.belief is not None else None
    decision = state.decision
    if decision is not None and not decision.tracking and decision.keys:
        decision = replace(decision, keys=mapping.remap_keys(decision.keys, old.cells, new.cells))
    nav = replace(state.nav, path_stamp_s=-math.inf)
    return replace(state, known=new, belief=belief, decision=decision, nav=nav)


def fold_scans(state: AgentState, scans: tuple[LaserScan, ...]) -> AgentState:
    """The newest scan and what it says of the way ahead (:func:`surroundings`); unmapped
    obstacles are watched only by pursuers under the paper's policies, which go round them on
    limit cycles."""
    if not scans:
        return state
    ctx = state.ctx
    s = scans[-1]
    watch = ctx.me.role is Role.PURSUER and uses_cycles(ctx)
    around = surroundings(s, state.pose, state.world.planner, ctx.config.robot.radius_m, ctx.nav, watch)
    return replace(state, scan=s, around=around)


def report_frame(r: EvaderReport) -> Frame:
    """A report as belief evidence (its footprint is cast on the receiver's own cells)."""
    o = r.observer
    return Frame(
        r.stamp_s, (o.x_m, o.y_m, o.theta_rad), r.pan_rad, r.fov_rad, r.range_m, r.position, r.covariance,
        None, r.bearing_rad, r.sigma_bearing_rad,
    )


def fold_messages(
    state: AgentState, msgs: tuple[Message, ...], now: float, log: Log
) -> tuple[AgentState, list[Frame]]:
    """Peers' states, teammates' evader reports (as belief frames and sightings), shared
    maps and the game's end."""
    if not msgs:
        return state, []
    me = state.ctx.me
    peers, seen = dict(state.peers.states), dict(state.peers.seen_s)
    est, over, lost = state.evader, state.game_over, state.peers.lost
    maps = state.peer_maps
    frames: list[Frame] = []
    for m in msgs:
        if m.sender == me:
            continue
        if isinstance(m, RobotState):
            peers[m.sender] = m
            seen[m.sender] = now
            if m.sender in lost:
                lost = lost - {m.sender}
                log.append((LogLevel.INFO, f"peer {m.sender} is back"))
        elif isinstance(m, EvaderReport):
            frames.append(report_frame(m))
            if m.position is not None and m.velocity_mps is not None:
                est = evader.tracked(est, m.position, m.stamp_s, m.sender, m.covariance, m.velocity_mps)
            elif m.position is not None:  # a sighting: the track by finite differences
                est = evader.sighted(est, m.position, m.stamp_s, m.sender, m.covariance)
                est = evader.track(est, [(m.stamp_s, m.position)])
        elif isinstance(m, MapUpdate):
            if m.sender.role is me.role and m.sender.role is Role.PURSUER:
                maps = {**maps, m.sender: m}
        elif isinstance(m, GameOver) and over is None:
            over = m
            log.append((LogLevel.INFO, f"game over ({m.reason}) announced by {m.sender}"))
    team = replace(state.peers, states=peers, seen_s=seen, lost=lost)
    return replace(state, peers=team, peer_maps=maps, evader=est, game_over=over), frames


def fold_lost(state: AgentState, lost: tuple[RobotId, ...], log: Log) -> AgentState:
    """Peers whose liveliness token went away: forgotten, decisions go on without them."""
    if not lost:
        return state
    p = state.peers
    for r in lost:  # after the game's end, peers leaving is expected
        if state.game_over is None:
            log.append((LogLevel.WARN, f"peer {r} lost; the team decides without it"))
        else:
            log.append((LogLevel.INFO, f"peer {r} left after the game's end"))
    team = replace(
        p,
        states={k: v for k, v in p.states.items() if k not in lost},
        seen_s={k: v for k, v in p.seen_s.items() if k not in lost},
        lost=p.lost | frozenset(lost),
    )
    return replace(state, peers=team)


def fold_detections(
    state: AgentState, sets: tuple[DetectionSet, ...]
) -> tuple[AgentState, list[EvaderReport]]:
    """This pursuer's detection sets into reports for the team (and the sighting).

    The most confident detection at least ``min_detection_confidence`` sure is a sighting:
    with a range it is a position (polar covariance turned Cartesian); without one a
    bearing-only detection, which the belief weights along the bearing. A frame without a sure
    detection is a negative observation of its footprint."""
    if not sets or state.pose is None or state.ctx.me.role is not Role.PURSUER:
        return state, []
    ctx = state.ctx
    reports: list[EvaderReport] = []
    est = state.evader
    pose = state.pose
    min_conf = ctx.config.game.min_detection_confidence
    tracking = ctx.config.game.tracking
    for ds in sets:
        sure = [d for d in ds.detections if d.confidence >= min_conf]
        best = max(sure, key=lambda d: d.confidence, default=None)
        pos: Point | None = None
        cov: tuple[float, float, float, float] | None = None
        vel: Point | None = None
        bearing: float | None = None
        sigma_b = 0.0
        t = track.fresh_evader(state, ds.stamp_s) if tracking else None
        if t is not None:  # the tracker's evader: its mean and covariance, whatever this frame saw
            pos, cov, vel = t.position, t.position_covariance, t.velocity
        elif tracking and best is not None:  # a marker the tracker has not confirmed: a bearing
            bearing, sigma_b = pose.theta_rad + best.bearing_rad, best.sigma_bearing_rad
        elif best is not None and best.range_m is not None:
            bearing = pose.theta_rad + best.bearing_rad
            c, s = math.cos(bearing), math.sin(bearing)
            pos = (pose.x_m + best.range_m * c, pose.y_m + best.range_m * s)
            # polar -> Cartesian covariance (range along c,s; bearing across)
            sr2, sb2 = best.sigma_range_m**2, (best.range_m * best.sigma_bearing_rad) ** 2
            cxy = c * s * (sr2 - sb2)
            cov = (c * c * sr2 + s * s * sb2, cxy, cxy, s * s * sr2 + c * c * sb2)
            est = evader.sighted(est, pos, ds.stamp_s, ctx.me, cov, newer_only=False)
            bearing = None
        elif best is not None:  # seen by the camera, no range: bearing-only, never a miss
            bearing, sigma_b = pose.theta_rad + best.bearing_rad, best.sigma_bearing_rad
        reports.append(
            EvaderReport(
                ctx.me, ds.stamp_s, pose, pos, cov, ds.camera_pan_rad, ds.fov_rad, ds.max_range_m,
                bearing, sigma_b, vel,
            )
        )
    return replace(state, evader=est), reports


def fold_belief(state: AgentState, frames: list[Frame], reports: list[EvaderReport]) -> AgentState:
    """Last tick's own frames and the teammates' frames into the belief; this tick's own
    reports wait for the next tick, so every pursuer folds the same frames."""
    if state.belief is None:
        return state
    folded = [*state.pending, *frames]
    belief = bel.fold(state.world.cells, state.belief, folded)
    est = state.evader
    if not state.ctx.config.game.tracking:  # the tracker's velocity, else finite differences
        seen = [(f.stamp_s, f.position) for f in bel.in_order(folded) if f.position is not None]
        est = evader.track(est, seen)
    return replace(state, belief=belief, evader=est, pending=tuple(report_frame(r) for r in reports))


def fresh_peers(peers: Peers, now: float, stale_s: float) -> Peers:
    """The peers heard from within ``stale_s``, in id order."""
    fresh = tuple(
        p for r, p in sorted(peers.states.items()) if now - peers.seen_s.get(r, -math.inf) < stale_s
    )
    return replace(peers, fresh=fresh)


def map_due(state: AgentState, now: float) -> bool:
    """Pursuers share their map every ``map_period_s`` once it holds a scan."""
    scans = state.localizer.scans if state.localizer is not None else state.mapped_scans
    return (
        state.own_map is not None
        and scans > 0
        and state.ctx.me.role is Role.PURSUER
        and now - state.map_sent_s >= state.ctx.team.map_period_s
    )


def team_map(state: AgentState) -> LogOddsGrid | None:
    """This robot's map merged with the latest maps its teammates shared (None for a robot
    that does not map: the evader)."""
    own = state.own_map
    if own is None:
        return None
    grids = [own, *(map_merge.from_update(m) for _, m in sorted(state.peer_maps.items()))]
    return map_merge.merge(grids, GridConfig())

