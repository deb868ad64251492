"""The tracking stage: this tick's laser moving objects and marker sightings into the JPDAF
tracks (:mod:`agent.estimation.tracking`), and the evader estimate from the evader's track.

Pursuers extract moving objects from the returns their map does not explain (the map they
were given, or their own map as it was before this tick's scan went in), with their
teammates' shared positions masked, and feed the camera's ranged marker detections; the
evader track is the one the marker confirms, kept through occlusions by the laser and the
motion model. The evader (``game.evader_sensing = "laser"``) tracks with its own laser on the
building it knows: every confirmed track is a body that may be a pursuer.
"""

from __future__ import annotations

from dataclasses import replace

from agent.core.state import AgentState
from agent.estimation import evader
from agent.estimation.occupancy import LogOddsGrid
from agent.estimation.tracking import tracker
from agent.estimation.tracking.moving import (
    StaticMap,
    marker_measurement,
    moving_objects,
    static_from_grid,
    static_from_logodds,
)
from agent.estimation.tracking.tracks import Measurement, Track
from agent.estimation.tracking.views import LaserView, camera_view, laser_view
from agent.navigation.limit_cycle import Mover
from agent.types import DetectionSet, LaserScan, Point, RobotId, Role


def tracks_on(state: AgentState) -> bool:
    """Whether this robot runs the tracker: pursuers with ``game.tracking``, the evader when it
    senses for itself."""
    g = state.ctx.config.game
    if state.ctx.me.role is Role.PURSUER:
        return g.tracking
    return laser_sensing(state)


def laser_sensing(state: AgentState) -> bool:
    """Whether the evader knows the pursuers only from its own laser (not the smart evader,
    whose worst case is the pursuers' shared states)."""
    g = state.ctx.config.game
    return state.ctx.me.role is Role.EVADER and g.evader_sensing == "laser" and g.evader_policy != "smart"


def _static(state: AgentState, before_map: LogOddsGrid | None) -> StaticMap | None:
    if state.ctx.grid is not None:
        return static_from_grid(state.ctx.grid)
    return static_from_logodds(before_map) if before_map is not None else None


def _teammates(state: AgentState) -> list[Point]:
    if state.ctx.me.role is not Role.PURSUER:
        return []
    return [(p.pose.x_m, p.pose.y_m) for p in state.peers.fresh if p.sender.role is Role.PURSUER]


def fold_tracks(
    state: AgentState,
    before_map: LogOddsGrid | None,
    scans: tuple[LaserScan, ...],
    sets: tuple[DetectionSet, ...],
    now: float,
) -> AgentState:
    """The tracks after this tick's newest scan and camera frames; the evader estimate from
    the evader track when it was detected since the last one."""
    if state.pose is None or not tracks_on(state):
        return state
    ctx, pose = state.ctx, state.pose
    cfg = ctx.tracking
    laser: list[Measurement] = []
    lview: LaserView | None = None
    if scans:
        scan = scans[-1]
        laser = moving_objects(scan, pose, _static(state, before_map), _teammates(state), ctx.moving)
        lview = laser_view(scan, pose)
    cameras = sets if ctx.me.role is Role.PURSUER else ()
    tracks = state.tracks
    if not cameras:
        tracks = tracker.step(tracks, now, laser, lview, (), None, cfg)
    for k, ds in enumerate(cameras):
        markers = [m for d in ds.detections if (m := marker_measurement(d, pose, ds.stamp_s)) is not None]
        first = k == 0
        tracks = tracker.step(
            tracks, now, laser if first else (), lview if first else None,
            markers, camera_view(ds, pose, lview), cfg,
        )
    state = replace(state, tracks=tracks)
    if ctx.me.role is not Role.PURSUER:
        return state
    t = tracker.evader(tracks)
    if t is None or t.last_hit_s < state.evader.stamp_s:  # a teammate's is newer: keep it
        return state
    est = evader.tracked(
        state.evader, t.position, t.last_hit_s, ctx.me, t.position_covariance, t.velocity, newer_only=False
    )
    return replace(state, evader=est)


def fresh_evader(state: AgentState, stamp_s: float) -> Track | None:
    """The evader track if a scan detected it within a laser period of ``stamp_s`` (a report
    of a camera frame then carries it)."""
    t = tracker.evader(state.tracks)
    if t is None or stamp_s - t.last_hit_s > state.ctx.tracking_fresh_s:
        return None
    return t


def bodies(state: AgentState) -> list[Point]:
    """Where the confirmed tracks other than the evader are (people, robots the laser sees)."""
    return [t.position for t in tracker.moving_obstacles(state.tracks)]


def movers(state: AgentState) -> list[Mover]:
    """The confirmed moving bodies other than the evader, for the limit-cycle role rule: they
    keep their course (no destination known), so this robot goes round them."""
    return [
        Mover(RobotId(Role.OBJECT, t.tid), t.position, t.velocity, None)
        for t in tracker.moving_obstacles(state.tracks)
    ]
