"""Folding a tick's inputs into the agent state: pose, the way ahead, peers, detections.

Each function takes the state and returns a new one (plus what it produced: log lines, the
frames and reports for the belief); none mutates what it is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from agent.config import Localization, PursuitPolicy
from agent.coordination import team_frames
from agent.core import mapping, track
from agent.core.state import AgentContext, AgentState, Peers, RejectCounts
from agent.estimation import belief as bel
from agent.estimation import evader, map_merge
from agent.estimation.belief import Frame
from agent.estimation.evader import EvaderEstimate
from agent.estimation.localization import localize, mask_robots
from agent.estimation.occupancy import GridConfig, LogOddsGrid, integrate_scan
from agent.navigation.clearance import surroundings
from agent.protocol.messages import (
    MAX_MAP_CELLS,
    EvaderReport,
    FrameLink,
    GameOver,
    MapUpdate,
    Message,
    MessageError,
    RobotState,
    check_plausible,
)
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
    others.extend(h.evader.position for h in state.hunts if h.evader.position is not None)  # several evaders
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
    if new.cells.n_nodes == 0:  # a map that walls the team in (a bad or hostile one): keep the old
        return replace(state, known=replace(old, built_s=now, sources=sources))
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


@dataclass(frozen=True, slots=True)
class Plausibility:
    """What a peer's message must satisfy before this agent uses it (:func:`fold_messages`)."""

    future_s: float = 5.0  # team clocks agree to well under a second; a loaded loop lags a few
    past_s: float = 60.0  # older news says nothing of now (and the belief folds it unpredicted)
    capture_margin_m: float = 1.0  # beyond r_s, for a claim: a tick of latency and two estimates' errors
    evidence_fresh_s: float = 1.0  # a teammate's pose or the evader estimate this old still counts
    outlier_sigma: float = 5.0  # a report this many sigmas off this agent's fresh estimate is an outlier
    pose_sigma_m: float = 0.25  # each robot's position error in the team frame (SLAM), added to both sides
    max_team_map_cells: int = MAX_MAP_CELLS  # the team map's bound: a 200 m square at 5 cm


PLAUSIBLE = Plausibility()
_WHY = {
    "invalid": "it fails the protocol's plausibility check",
    "future": "it is stamped too far in the future",
    "stale": "it is stamped too far in the past",
    "map_resolution": "its map is not on the team grid's resolution",
    "map_extent": "its map would grow the team map beyond its bound",
    "game_over": "the evidence here does not support its end of the game",
    "outlier": "its evader position is many sigmas off the fresh estimate (down-weighted)",
}


def _reject(rejected: RejectCounts, kind: str, m: Message, log: Log) -> RejectCounts:
    """``rejected`` with one more ``kind``; a WARN line the first time a kind is seen."""
    if getattr(rejected, kind) == 0:
        more = "further ones are counted, not logged"
        who = m.sender if isinstance(m.sender, RobotId) else "an unnamed sender"
        log.append((LogLevel.WARN, f"message from {who} dropped or discounted: {_WHY[kind]} ({more})"))
    return rejected.add(kind)


def _implausible(state: AgentState, m: Message, maps: dict[RobotId, MapUpdate], now: float,
                 cfg: Plausibility) -> str | None:
    """Why a peer's message cannot be used (a :class:`RejectCounts` field name), or None."""
    try:
        check_plausible(m)
    except MessageError:
        return "invalid"
    if m.stamp_s > now + cfg.future_s:
        return "future"
    if m.stamp_s < now - cfg.past_s:
        return "stale"
    if isinstance(m, MapUpdate) and m.sender.role is Role.PURSUER and state.ctx.me.role is Role.PURSUER:
        if not math.isclose(m.resolution_m, GridConfig().resolution_m, rel_tol=1e-9):
            return "map_resolution"
        own = state.own_map
        if own is not None:
            others = [g for r, g in sorted(maps.items()) if r != m.sender]
            rows, cols = map_merge.merged_shape([own, *others, m])
            if rows * cols > cfg.max_team_map_cells:
                return "map_extent"
    return None


def _outlier(state: AgentState, est: EvaderEstimate, m: EvaderReport, cfg: Plausibility) -> float | None:
    """The squared distance between a teammate's reported evader position and this agent's
    estimate when that is fresh (within ``evidence_fresh_s`` of the report) and the report
    lies more than ``outlier_sigma`` sigmas from it (Mahalanobis, both covariances, each
    robot's pose error and the evader's motion between the stamps); None when consistent or
    when there is nothing fresh to compare with."""
    if m.position is None or est.position is None or abs(m.stamp_s - est.stamp_s) > cfg.evidence_fresh_s:
        return None
    moved = state.ctx.config.game.evader_speed_mps * abs(m.stamp_s - est.stamp_s)
    floor = 2.0 * cfg.pose_sigma_m**2 + moved**2
    s = np.diag([floor, floor])
    for c in (m.covariance, est.covariance):
        if c is not None:
            s = s + np.array(c, dtype=np.float64).reshape(2, 2)
    d = np.subtract(m.position, est.position)
    m2 = float(d @ np.linalg.solve(s, d))
    return float(d @ d) if m2 > cfg.outlier_sigma**2 else None


def _downweighted(r: EvaderReport, spread_m2: float) -> Frame:
    """An outlying report as weak belief evidence: its covariance widened by the squared
    disagreement, so it nudges the belief without moving it (and is no sighting)."""
    f = report_frame(r)
    c = f.covariance or (0.0, 0.0, 0.0, 0.0)
    return replace(f, covariance=(c[0] + spread_m2, c[1], c[2], c[3] + spread_m2))


def _plausible_end(state: AgentState, m: GameOver, peers: dict[RobotId, RobotState],
                   seen: dict[RobotId, float], est: EvaderEstimate, now: float, cfg: Plausibility) -> bool:
    """Whether to believe a game-over announcement. The referee's (``Role.WORLD``) always; a
    robot's only as a capture by a pursuer (a pursuer claims only its own). The claim is
    checked where this agent has evidence: the capturing pursuer's position (this robot's
    own pose, else that pursuer's last state heard within ``evidence_fresh_s``) must be within
    r_s + ``capture_margin_m`` of the evader (this robot's own pose for the evader, else its
    evader estimate if at most ``evidence_fresh_s`` old). Without evidence either way the
    claim is believed: a pursuer that has lost sight of the evader cannot gainsay one that
    sees it."""
    if m.sender.role is Role.WORLD:
        return True
    by = m.captured_by
    if m.reason != "capture" or by is None or by.role is not Role.PURSUER:
        return False
    if m.sender.role is Role.PURSUER and m.sender != by:
        return False
    me, pose = state.ctx.me, state.pose
    claimant: Point | None = None
    if by == me:
        claimant = (pose.x_m, pose.y_m) if pose is not None else None
    elif by in peers and now - seen.get(by, -math.inf) <= cfg.evidence_fresh_s:
        claimant = (peers[by].pose.x_m, peers[by].pose.y_m)
    target: Point | None = None
    if me.role is Role.EVADER and me.number == m.evader:
        target = (pose.x_m, pose.y_m) if pose is not None else None
    elif est.position is not None and now - est.stamp_s <= cfg.evidence_fresh_s:
        target = est.position
    if claimant is None or target is None:
        return True
    return math.dist(claimant, target) <= state.ctx.config.game.capture_radius_m + cfg.capture_margin_m


def fold_messages(
    state: AgentState, msgs: tuple[Message, ...], now: float, log: Log, cfg: Plausibility = PLAUSIBLE
) -> tuple[AgentState, list[Frame]]:
    """Peers' states, teammates' evader reports (as belief frames and sightings), shared
    maps and the game's end.

    Nothing is used unchecked (``cfg``): a message that fails the protocol's plausibility
    check, or is stamped more than ``future_s`` ahead of ``now`` or ``past_s`` behind it, is
    dropped; so is a map on another resolution than the team grid's or one that would grow the
    team map beyond ``max_team_map_cells``, and an end of game the evidence here does not
    support (:func:`_plausible_end`, judged on the tick's last states). A teammate's evader
    report far off this agent's fresh estimate (:func:`_outlier`) is no sighting and enters the
    belief down-weighted. Each is counted in ``state.rejected``, the first of a kind logged."""
    if not msgs:
        return state, []
    me = state.ctx.me
    peers, seen = dict(state.peers.states), dict(state.peers.seen_s)
    est, over, lost = state.evader, state.game_over, state.peers.lost
    maps = state.peer_maps
    rejected = state.rejected
    team = state.frames
    frames: list[Frame] = []
    ends: list[GameOver] = []
    for m in msgs:
        if m.sender == me:
            continue
        why = _implausible(state, m, maps, now, cfg)
        if why is not None:
            rejected = _reject(rejected, why, m, log)
            continue
        if isinstance(m, FrameLink):
            team = team_frames.heard_link(team, m)
            continue
        team = team_frames.hold(team, m)  # the latest in its own frame, for merging and refits
        placed = _placed(team, m)
        if placed is None:  # a teammate whose frame is not linked yet: not used
            continue
        m = placed
        if isinstance(m, RobotState):
            peers[m.sender] = m
            seen[m.sender] = now
            if m.sender in lost:
                lost = lost - {m.sender}
                log.append((LogLevel.INFO, f"peer {m.sender} is back"))
        elif isinstance(m, EvaderReport):
            spread = _outlier(state, est, m, cfg)
            if spread is not None:
                rejected = _reject(rejected, "outlier", m, log)
                frames.append(_downweighted(m, spread))
                continue
            frames.append(report_frame(m))
            if m.position is not None and m.velocity_mps is not None:
                est = evader.tracked(est, m.position, m.stamp_s, m.sender, m.covariance, m.velocity_mps)
            elif m.position is not None:  # a sighting: the track by finite differences
                est = evader.sighted(est, m.position, m.stamp_s, m.sender, m.covariance)
                est = evader.track(est, [(m.stamp_s, m.position)])
        elif isinstance(m, MapUpdate):
            if m.sender.role is me.role and m.sender.role is Role.PURSUER:
                maps = {**maps, m.sender: m}
        elif isinstance(m, GameOver):
            ends.append(m)
    n, captured, captured_s = state.ctx.config.game.evaders, state.captured, state.captured_s
    for m in ends:
        if over is not None:
            break
        several = n > 1 and m.reason == "capture"
        if several and m.evader in captured:
            continue  # heard already
        judged = est if not several or m.evader == 0 else _hunt_estimate(state, m.evader)
        if _plausible_end(state, m, peers, seen, judged, now, cfg):
            if several:  # that evader leaves the game; the game ends with the last one
                captured, captured_s = captured | {m.evader}, {**captured_s, m.evader: m.stamp_s}
                if captured < set(range(n)) and me != RobotId(Role.EVADER, m.evader):
                    said = f"evader/{m.evader} captured by {m.captured_by}: it leaves the game"
                    log.append((LogLevel.INFO, said))
                    continue
            over = m
            log.append((LogLevel.INFO, f"game over ({m.reason}) announced by {m.sender}"))
        else:
            rejected = _reject(rejected, "game_over", m, log)
    known = replace(state.peers, states=peers, seen_s=seen, lost=lost)
    state = replace(
        state, peers=known, peer_maps=maps, evader=est, game_over=over, rejected=rejected, frames=team,
        captured=captured, captured_s=captured_s,
    )
    return state, frames


def _hunt_estimate(state: AgentState, k: int) -> EvaderEstimate:
    """Evader k's estimate (k >= 1; an empty one for a number this agent does not hunt)."""
    return state.hunts[k - 1].evader if 0 < k <= len(state.hunts) else EvaderEstimate()


def _placed(frames: team_frames.TeamFrames, m: Message) -> Message | None:
    """``m`` in this robot's frame (the state transformation), or None when its frame is not
    linked to this robot's yet; messages without positions pass as they are."""
    if not isinstance(m, (RobotState, EvaderReport, MapUpdate)):
        return m
    t = team_frames.transform_to(frames, m.frame)
    if t is None:
        return None
    if m.frame == frames.mine:
        return m
    if isinstance(m, RobotState):
        return team_frames.transform_state(m, t, frames.mine)
    if isinstance(m, EvaderReport):
        return team_frames.transform_report(m, t, frames.mine)
    return map_merge.transformed(m, t, frames.mine)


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


def fresh_peers(peers: Peers, now: float, stale_s: float, log: Log | None = None) -> Peers:
    """The peers heard from within ``stale_s``, in id order; a peer silent for longer is lost.

    This is the team's heartbeat: every agent publishes its state every tick, so an agent
    whose loop stopped (frozen, hung, cut off) is lost after ``stale_s`` although its
    liveliness token lives until Zenoh's lease runs out. Its last state is kept: the next one
    it sends brings it back (:func:`fold_messages`). Newly lost peers are logged into ``log``."""
    fresh: list[RobotState] = []
    silent: list[RobotId] = []
    for r, p in sorted(peers.states.items()):
        if now - peers.seen_s.get(r, -math.inf) < stale_s:
            fresh.append(p)
        elif r not in peers.lost:
            silent.append(r)
    if not silent:
        return replace(peers, fresh=tuple(fresh))
    if log is not None:
        log.extend((LogLevel.WARN, f"peer {r} silent for {stale_s:g} s; the team decides without it")
                   for r in silent)
    return replace(peers, fresh=tuple(fresh), lost=peers.lost | frozenset(silent))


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

