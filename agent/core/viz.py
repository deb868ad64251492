"""What the agent shows: viz items (plain values, no Rerun) for what changed this tick.

Paths, goals, the active limit cycle, the team's targets and capture points, the role label,
the belief, the team map and (on a blank map) its frontiers; the heavier items on the periods of
:class:`agent.core.state.VizTiming`.
"""

from __future__ import annotations

import math

import numpy as np

from agent.core.fold import team_map
from agent.core.state import AgentState
from agent.estimation import belief as bel
from agent.estimation.belief import Belief, BeliefGrid
from agent.estimation.occupancy import LogOddsGrid, occupied_255
from agent.estimation.tracking.tracks import Track, Tracks
from agent.maps.frontiers import frontiers
from agent.types import Point
from agent.viz.events import VizGrid, VizItem, VizLines, VizPoints, VizText


def _circle(centre: Point, radius_m: float, n: int = 32) -> tuple[Point, ...]:
    return tuple(
        (centre[0] + radius_m * math.cos(a), centre[1] + radius_m * math.sin(a))
        for a in (2.0 * math.pi * k / n for k in range(n + 1))
    )


def items(state: AgentState, before: AgentState) -> tuple[VizItem, ...]:
    """What changed since the tick before: path, goal, the active limit cycle, the team's
    targets and capture points (on a new decision, else at most every ``role_ticks`` ticks);
    the role label every ``role_ticks`` ticks and (pursuers) the belief map every
    ``belief_ticks`` ticks."""
    me, every = state.ctx.me, state.ctx.viz
    if not every.drawn:
        return ()
    base = f"world/agents/{me.role.value}{me.number}"
    out: list[VizItem] = []
    pose = state.pose
    nav, was = state.nav, before.nav
    if pose is not None and nav.path is not was.path:
        strips = (((pose.x_m, pose.y_m), *nav.path),) if nav.path else ()
        out.append(VizLines(f"{base}/path", strips, (80, 160, 255)))
    if nav.goal != was.goal or state.phase != before.phase:
        goal = (nav.goal,) if nav.goal is not None else ()
        out.append(VizPoints(f"{base}/goal", goal, 0.12, (255, 200, 0), (state.phase.value,) * len(goal)))
    a, d = nav.avoidance, state.decision
    if a != was.avoidance:
        colour = (255, 120, 0) if a is not None and a.sigma > 0 else (0, 200, 120)
        out.append(VizLines(f"{base}/limit_cycle", (_circle(a.centre, a.radius_m),) if a else (), colour))
    if pose is not None and (state.tick % every.role_ticks == 1 or a != was.avoidance):
        role = d.roles.get(me, state.phase.value) if d is not None else state.phase.value
        label = f"{role}, avoiding {a.obstacle or 'an obstacle'}" if a is not None else role
        out.append(VizPoints(f"{base}/role", ((pose.x_m, pose.y_m),), 0.05, (255, 255, 255), (label,)))
    fresh_decision = state.decided_s != before.decided_s or state.tick % every.role_ticks == 1
    if d is not None and d is not before.decision and fresh_decision:
        ids = sorted(d.targets)
        hunting = state.assignment.hunting if state.assignment is not None else {}  # several evaders
        hunts = {i: f" -> evader/{k}" for i, k in hunting.items()}
        out.append(VizPoints(f"{base}/targets", tuple(d.targets[i] for i in ids), 0.15, (255, 140, 0),
                             tuple(f"{i} {d.roles.get(i, '')}{hunts.get(i, '')}" for i in ids)))
        out.append(VizPoints(f"{base}/capture_points", d.slots, 0.1, (255, 0, 200)))
        estimate = (d.evader,) if d.evader is not None else ()
        out.append(VizPoints(f"{base}/evader_estimate", estimate, 0.2, (255, 60, 60)))
    if state.tracks is not before.tracks and state.tick % every.track_ticks == 0:
        out.extend(_tracks(state.tracks, f"{base}/tracks"))
    if state.belief is not None and state.tick % every.belief_ticks == 1:
        out.append(_belief_image(state.world.cells, state.belief, f"{base}/belief"))
        out.extend(_hunts(state, base))
    if state.own_map is not None and state.tick % every.map_ticks == 1:
        merged = team_map(state)
        assert merged is not None
        out.append(_map_image(merged, f"{base}/team_map"))
        if state.ctx.blank:
            found = frontiers(state.world.planner)
            out.append(VizPoints(f"{base}/frontiers", tuple(map(tuple, found.points(state.world.planner))),
                                 0.06, (0, 220, 255)))
    if state.tick == 1:
        out.append(VizText("events", f"{me} started"))
    return tuple(out)


def _hunts(state: AgentState, base: str) -> list[VizItem]:
    """Several evaders: each other evader's belief (``belief_evader<k>``) and every active
    evader's latest estimate, labelled with its id."""
    if not state.hunts:
        return []
    out: list[VizItem] = [
        _belief_image(state.world.cells, h.belief, f"{base}/belief_evader{k}")
        for k, h in enumerate(state.hunts, start=1)
        if h.belief is not None and k not in state.captured
    ]
    seen = [(k, e.position) for k, e in enumerate((state.evader, *(h.evader for h in state.hunts)))
            if e.position is not None and k not in state.captured]
    out.append(VizPoints(f"{base}/evader_estimates", tuple(p for _, p in seen), 0.2, (255, 60, 60),
                         tuple(f"evader/{k}" for k, _ in seen)))
    return out


def _tracks(tracks: Tracks, path: str) -> tuple[VizPoints, VizPoints]:
    """The confirmed tracks, labelled with their id and speed: the evader's red, the others
    (people, robots the laser sees) grey."""
    def points(shown: tuple[Track, ...], sub: str, colour: tuple[int, int, int]) -> VizPoints:
        labels = tuple(f"#{t.tid} {t.speed_mps:.1f} m/s" for t in shown)
        return VizPoints(f"{path}/{sub}", tuple(t.position for t in shown), 0.25, colour, labels)

    ev = tracks.evader_id
    return (
        points(tuple(t for t in tracks.confirmed if t.tid == ev), "evader", (255, 60, 60)),
        points(tuple(t for t in tracks.confirmed if t.tid != ev), "bodies", (170, 170, 170)),
    )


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
