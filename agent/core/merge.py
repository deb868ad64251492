"""The map-merging stage of a tick: finding the teammates' frames (unknown start poses).

A pursuer that started in its own frame (``game.unknown_starts``) holds each unlinked
teammate's latest map (:mod:`agent.coordination.team_frames`). Every ``register_s`` per
teammate, once both maps hold enough of the building, it registers that map against its own
(:func:`agent.maps.registration.register`, verified there); a transform is accepted only when
two registrations on different maps of that teammate agree (a wrong merge bends every shared
map and sighting, a late one only delays). Accepted links, the teammates' links (inverted)
and their compositions are resolved into the links in use; a newly linked teammate's held
map joins the team map at once, and this pursuer announces its own links (``FrameLink``).

At most one registration runs per tick, so a tick's cost stays bounded however many
teammates are unlinked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from agent.coordination import rendezvous as rdv
from agent.coordination import team_frames as tf
from agent.coordination.team_frames import Candidate, Link, LinkSource, TeamFrames
from agent.core.state import AgentState
from agent.estimation import map_merge
from agent.estimation.occupancy import LogOddsGrid
from agent.protocol.messages import FrameLink
from agent.types import LogLevel, Pose2, RobotId, Role

Log = list[tuple[LogLevel, str]]


@dataclass(frozen=True, slots=True)
class MergeConfig:
    """When a pursuer tries to register a teammate's map, and what it takes to accept."""

    register_s: float = 4.0  # per teammate: maps change every 2 s; a registration costs 0.13-0.2 s (CPU)
    min_known_cells: int = 4000  # ~10 m^2 at 5 cm: less than a room says nothing unique
    confirmations: int = 2  # registrations on different maps that must agree before a link


DEFAULT_MERGE = MergeConfig()


def _known_cells(g: LogOddsGrid) -> int:
    return int(np.count_nonzero(np.abs(g.logodds) > 0.05))


def _register(own: LogOddsGrid, peer: LogOddsGrid) -> tuple[Pose2, float] | None:
    """The verified transform of ``peer``'s map into ``own``'s frame, or None."""
    from agent.maps.registration import register  # the registration needs OpenCV features: load on use

    r = register(own, peer)
    if not r.accepted or r.transform is None:
        return None
    t = r.transform
    return Pose2(t.x_m, t.y_m, t.theta_rad), float(r.score)


def fold_frames(
    state: AgentState, now: float, log: Log, cfg: MergeConfig = DEFAULT_MERGE
) -> tuple[AgentState, list[FrameLink]]:
    """Registration of one due teammate's map, links resolved, newly linked teammates' maps
    placed, own links announced (see the module docstring)."""
    frames = state.frames
    if frames.known or state.ctx.me.role is not Role.PURSUER:
        return state, []
    me = state.ctx.me
    by_map = "map" in state.ctx.config.game.frame_sources
    candidates = dict(state.merge_candidates)
    tried = dict(state.merge_tried_s)
    own_map = state.own_map
    if by_map and own_map is not None and _known_cells(own_map) >= cfg.min_known_cells:
        due = [
            r
            for r, m in sorted(frames.held_maps.items())
            if r not in frames.links
            and now - tried.get(r, -math.inf) >= cfg.register_s
            and (r not in candidates or candidates[r].map_stamp_s < m.stamp_s)
        ]
        if due:
            peer = min(due, key=lambda r: tried.get(r, -math.inf))  # the longest waiting
            held = frames.held_maps[peer]
            tried[peer] = now
            grid = map_merge.from_update(held)
            found = _register(own_map, grid) if _known_cells(grid) >= cfg.min_known_cells else None
            frames, candidates = _candidate(frames, candidates, peer, found, held.stamp_s, now, cfg, log)
    frames, linked = tf.resolve(frames, now)
    maps = state.peer_maps
    for r in linked:
        link = frames.links[r]
        log.append((LogLevel.INFO, f"frame of {r} merged ({link.source.value}, score {link.score:.2f})"))
        waiting = frames.held_maps.get(r)
        if waiting is not None:
            maps = {**maps, r: map_merge.transformed(waiting, link.transform, frames.mine)}
    frames, announce = tf.announcements(frames, me, now)
    state = replace(state, frames=frames, peer_maps=maps, merge_candidates=candidates, merge_tried_s=tried)
    return state, announce


def _candidate(
    frames: TeamFrames,
    candidates: dict[RobotId, Candidate],
    peer: RobotId,
    found: tuple[Pose2, float] | None,
    map_stamp_s: float,
    now: float,
    cfg: MergeConfig,
    log: Log,
) -> tuple[TeamFrames, dict[RobotId, Candidate]]:
    """One registration's outcome folded into the candidates; an own link once enough agree."""
    if found is None:
        return frames, candidates
    t, score = found
    prev = candidates.get(peer)
    count = prev.count + 1 if prev is not None and tf.agree(prev.transform, t, tf.FramesConfig()) else 1
    if prev is not None and count == 1:
        log.append((LogLevel.INFO, f"registration with {peer}'s map disagrees with the last: starting over"))
    if count >= cfg.confirmations:
        link = Link(t, score, LinkSource.MAP, now)
        return tf.with_own(frames, peer, link), {r: c for r, c in candidates.items() if r != peer}
    return frames, {**candidates, peer: Candidate(t, score, count, map_stamp_s)}


def fold_rendezvous(
    state: AgentState, log: Log, cfg: rdv.RendezvousConfig = rdv.DEFAULT_RENDEZVOUS
) -> AgentState:
    """This tick's tracks paired with the unlinked teammates' states; a teammate whose frame
    one track fixes (:func:`agent.coordination.rendezvous.links`) is linked, unless a pending
    map registration of it disagrees (then neither is trusted yet)."""
    frames = state.frames
    if frames.known or state.ctx.me.role is not Role.PURSUER or state.pose is None or state.scan is None:
        return state
    if "rendezvous" not in state.ctx.config.game.frame_sources:
        return state
    # teammates not placed by this robot's own map registration: seen ones link or refine
    open_ = {
        r for r in frames.held_states if r not in frames.own or frames.own[r].source is LinkSource.RENDEZVOUS
    }
    held = {r: m for r, m in frames.held_states.items() if r in open_}
    evidence = rdv.observe(
        frames.sightings, held, state.tracks.confirmed, state.pose, state.scan.stamp_s, cfg
    )
    frames = replace(frames, sightings=rdv.forget(evidence, open_))
    now = state.scan.stamp_s
    if state.localizer is not None and state.localizer.scans % cfg.fit_every != 0:
        return replace(state, frames=frames)
    for f in rdv.links(frames.sightings, cfg):
        pending = state.merge_candidates.get(f.peer)
        if pending is not None and not tf.agree(pending.transform, f.transform, tf.FramesConfig()):
            continue
        in_use = frames.links.get(f.peer)
        if in_use is not None and not tf.agree(in_use.transform, f.transform, REFIT_AGREE):
            continue  # a fit that contradicts the link in use (heard, composed or own) is not believed
        had = frames.own.get(f.peer)
        if had is not None and (had.inliers >= f.inliers or had.score >= f.score):
            continue  # a refit must rest on more sightings, and fit them better, than the link
        else:
            log.append(
                (
                    LogLevel.INFO,
                    f"saw {f.peer} move: rendezvous on {f.inliers} sightings, rms {f.rms_m:.3f} m",
                )
            )
        link = Link(
            f.transform, f.score, LinkSource.RENDEZVOUS, now if had is None else had.accepted_s, f.inliers
        )
        frames = tf.with_own(frames, f.peer, link)
    return replace(state, frames=frames)


REFIT_AGREE = tf.FramesConfig(agree_m=0.5, agree_rad=math.radians(5.0))
"""A rendezvous refit this close to the link it refines is the same link, better measured."""
