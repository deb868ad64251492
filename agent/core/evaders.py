"""Several evaders (issue 18): each evader's estimate, belief and tracks, captures one by one.

Evader k (``evader/k``) wears marker hue ``game.marker_hues[k]``; detections and reports
name their evader. Evader/0's part of a pursuer's state is :class:`AgentState`'s own
``evader``, ``belief``, ``pending`` and ``tracks`` (so with one evader nothing changes);
evader/1 on are :class:`Hunt` s. Each hunt is folded by the same stages as evader/0
(:func:`fold_others`): run on a *view* of the state whose evader fields are the hunt's, fed
only that evader's detections and reports, so each belief is updated by its evader's
sightings and by every frame that misses it (a frame that saw evader/1 is a miss for
evader/0), and a sighting of one never moves another's belief. Each hunt has its own JPDAF
tracker on the laser and its marker: the evader track is the one its colour confirms; the
others' bodies are moving obstacles to it.

A capture (:class:`GameOver` naming the evader) takes that evader out of the game: the
evader itself stops, the pursuers stop folding and hunting it (:func:`announce`); the game
ends with the last capture, or at the time limit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from agent.coordination import several
from agent.core import fold, mapping, track
from agent.core.mapping import KnownMap
from agent.core.state import AgentState, Hunt
from agent.estimation import belief as bel
from agent.estimation.evader import EvaderEstimate
from agent.estimation.occupancy import LogOddsGrid
from agent.protocol.messages import EvaderReport, GameOver, Message
from agent.types import DetectionSet, LaserScan, LogLevel, Point, RobotId, Role

T = TypeVar("T")
REVIVE_GRACE_S = 2.0  # ours: frames and reports in flight at a capture are older than this
REVIVE_SIGHTINGS = 3  # ours: one stray blob of a captured evader's hue does not bring it back


def count(state: AgentState) -> int:
    """How many evaders the game has (``game.evaders``)."""
    return state.ctx.config.game.evaders


def active(state: AgentState) -> list[int]:
    """The evaders not captured yet, in number order."""
    return [k for k in range(count(state)) if k not in state.captured]


def estimate(state: AgentState, k: int) -> EvaderEstimate:
    """Evader k's estimate (an empty one for a number this agent does not hunt)."""
    if k == 0:
        return state.evader
    return state.hunts[k - 1].evader if k - 1 < len(state.hunts) else EvaderEstimate()


def view(state: AgentState, k: int) -> AgentState:
    """``state`` as if evader k were the only one: its estimate, belief, frames and tracks."""
    if k == 0:
        return state
    h = state.hunts[k - 1]
    return replace(state, evader=h.evader, belief=h.belief, pending=h.pending, tracks=h.tracks)


def put(seen: AgentState, k: int, main: AgentState) -> AgentState:
    """``seen`` (a :func:`view` of evader k, folded) with its evader fields stored back as
    hunt k and ``main``'s (evader/0's) restored."""
    if k == 0:
        return seen
    hunt = Hunt(seen.evader, seen.belief, seen.pending, seen.tracks)
    hunts = (*main.hunts[: k - 1], hunt, *main.hunts[k:])
    return replace(seen, evader=main.evader, belief=main.belief, pending=main.pending, tracks=main.tracks,
                   hunts=hunts)


def as_evader(
    state: AgentState, k: int, fn: Callable[[AgentState], tuple[AgentState, T]]
) -> tuple[AgentState, T]:
    """``fn`` run on evader k's view of ``state``, the result stored back."""
    seen, out = fn(view(state, k))
    return put(seen, k, state), out


def of_evader(sets: tuple[DetectionSet, ...], k: int) -> tuple[DetectionSet, ...]:
    """The detection sets with only evader k's detections (an empty set is a miss for it)."""
    return tuple(replace(s, detections=tuple(d for d in s.detections if d.evader == k)) for s in sets)


def split_reports(
    state: AgentState, msgs: tuple[Message, ...]
) -> tuple[tuple[Message, ...], dict[int, list[Message]]]:
    """The messages for evader/0's fold (all but other evaders' reports) and each other
    hunted evader's reports (a captured evader's, or a number out of range, are dropped)."""
    if count(state) == 1:
        return msgs, {}
    main: list[Message] = []
    others: dict[int, list[Message]] = {}
    for m in msgs:
        if isinstance(m, EvaderReport) and m.evader != 0:
            if 0 < m.evader < count(state) and m.evader not in state.captured:
                others.setdefault(m.evader, []).append(m)
        else:
            main.append(m)
    return tuple(main), others


def carry(state: AgentState, old: KnownMap) -> AgentState:
    """After a blank-map rebuild (:func:`fold.fold_known`): the hunts' beliefs carried to the
    new cells, the assignment's search cells remapped (evader/0's were, by ``fold_known``)."""
    new = state.world
    if new is old or new.cells is old.cells:
        return state
    hunts = tuple(
        replace(h, belief=mapping.carry_belief(h.belief, old.cells, new.cells)) if h.belief is not None else h
        for h in state.hunts
    )
    a = state.assignment
    if a is not None and a.search is not None and not a.search.tracking and a.search.keys:
        search = replace(a.search, keys=mapping.remap_keys(a.search.keys, old.cells, new.cells))
        # with no evader tracked the team's decision is the search's (state.decision, remapped
        # by fold_known, comes from it again on the next tick)
        a = replace(a, search=search, decision=search if a.decision is a.search else a.decision)
    return replace(state, hunts=hunts, assignment=a)


def fold_others(
    state: AgentState,
    before_map: LogOddsGrid | None,
    scans: tuple[LaserScan, ...],
    sets: tuple[DetectionSet, ...],
    reports: dict[int, list[Message]],
    now: float,
    log: fold.Log,
) -> tuple[AgentState, list[EvaderReport]]:
    """Evader/1 on through the stages evader/0 went through this tick (module docstring):
    teammates' reports, tracks, own detections into reports (naming the evader), belief."""
    out: list[EvaderReport] = []
    for k in range(1, len(state.hunts) + 1):
        if k in state.captured:
            continue
        mine = of_evader(sets, k)

        def stages(
            v: AgentState, k: int = k, mine: tuple[DetectionSet, ...] = mine
        ) -> tuple[AgentState, list[EvaderReport]]:
            v, frames = fold.fold_messages(v, tuple(reports.get(k, ())), now, log)
            v = track.fold_tracks(v, before_map, scans, mine, now)
            v, made = fold.fold_detections(v, mine)
            return fold.fold_belief(v, frames, made), made

        state, made = as_evader(state, k, stages)
        out.extend(replace(r, evader=k) for r in made)
    return state, out


def announce(state: AgentState, over: GameOver, log: fold.Log) -> AgentState:
    """``state`` after a capture of ``over.evader`` was announced (here or by a peer): the game
    is over when it was the last evader, or for the evader captured itself; otherwise that
    evader has left the game."""
    if over.reason != "capture" or count(state) == 1:
        return replace(state, game_over=over)
    captured = state.captured | {over.evader}
    captured_s = {**state.captured_s, over.evader: over.stamp_s}
    if captured >= set(range(count(state))) or state.ctx.me == RobotId(Role.EVADER, over.evader):
        return replace(state, captured=captured, captured_s=captured_s, game_over=over)
    log.append((LogLevel.INFO, f"evader/{over.evader} captured by {over.captured_by}: it leaves the game"))
    return replace(state, captured=captured, captured_s=captured_s)


def revive(
    state: AgentState, msgs: tuple[Message, ...], sets: tuple[DetectionSet, ...], log: fold.Log
) -> AgentState:
    """A captured evader seen again was not captured: a capture is judged on estimates (a
    quarter metre off near r_s) and a captured evader takes its marker down, so
    :data:`REVIVE_SIGHTINGS` sure sightings of its marker (own frames, teammates' reports with a
    position) stamped more than :data:`REVIVE_GRACE_S` after the announcement put it back in
    the game (ours: without it one false capture would have the team ignore that evader)."""
    if not state.captured or state.game_over is not None or state.ctx.me.role is not Role.PURSUER:
        return state
    sure = state.ctx.config.game.min_detection_confidence
    counts = dict(state.seen_after)
    for k in state.captured:
        after = state.captured_s.get(k, math.inf) + REVIVE_GRACE_S
        own = sum(1 for s in sets if s.stamp_s > after and any(d.evader == k and d.confidence >= sure
                                                                 for d in s.detections))
        told = sum(1 for m in msgs if isinstance(m, EvaderReport) and m.evader == k
                   and m.position is not None and m.stamp_s > after)
        counts[k] = counts.get(k, 0) + own + told
    back = {k for k in state.captured if counts[k] >= REVIVE_SIGHTINGS}
    if not back:
        return replace(state, seen_after=counts)
    log.extend((LogLevel.WARN, f"evader/{k} seen after its capture: back in the game") for k in sorted(back))
    return replace(
        state, captured=state.captured - back, seen_after={k: n for k, n in counts.items() if k not in back},
        captured_s={k: t for k, t in state.captured_s.items() if k not in back},
    )


def tracked(state: AgentState, k: int, now: float) -> bool:
    """Whether evader k was detected within ``game.sighting_timeout_s``."""
    return estimate(state, k).detected_s >= now - state.ctx.config.game.sighting_timeout_s


def velocity(state: AgentState, k: int, now: float) -> Point:
    """Evader k's estimated velocity while its last detection is recent, else zero (m/s)."""
    est = estimate(state, k)
    return est.velocity if now - est.detected_s < state.ctx.team.velocity_fresh_s else (0.0, 0.0)


def beliefs(state: AgentState) -> dict[int, NDArray[np.float64]]:
    """The active evaders' belief vectors (pursuers)."""
    out: dict[int, NDArray[np.float64]] = {}
    for k in active(state):
        b = state.belief if k == 0 else state.hunts[k - 1].belief
        if b is not None:
            out[k] = b.p
    return out


def decide(state: AgentState, team: dict[RobotId, Point], now: float) -> AgentState:
    """The team's decision with several evaders (:mod:`agent.coordination.several`), re-made
    on the decision period or when the team, the tracked evaders or the active ones change;
    between decisions the hunted evaders' targets follow their beliefs."""
    ctx, pose = state.ctx, state.pose
    assert pose is not None and state.belief is not None
    g, timing = ctx.config.game, ctx.team
    live = active(state)
    seen = {k: velocity(state, k, now) for k in live if tracked(state, k, now)}
    prev = state.assignment
    period = timing.decide_s if seen else timing.search_decide_s
    due = (
        prev is None
        or prev.tracked != frozenset(seen)
        or prev.active != frozenset(live)
        or set(prev.decision.targets) != set(team)
        or math.floor(now / period) != math.floor(state.decided_s / period)
    )
    cells = state.world.cells
    stamp = state.belief.stamp_s
    if due:
        dt = now + g.period_s - stamp
        predicted = {k: bel.predict(cells, p, dt) for k, p in beliefs(state).items()}
        a = several.decide(g, cells, predicted, team, ctx.me, seen, prev, pose.theta_rad, state.world.planner)
        state = replace(state, decided_s=now)
    else:
        assert prev is not None
        a = prev
        if seen and stamp != state.decision_stamp_s:
            a = several.follow(prev, g, cells, beliefs(state), team, seen, ctx.me)
    return replace(state, assignment=a, decision=a.decision, decision_stamp_s=stamp)


def hunted(state: AgentState) -> int:
    """The evader this pursuer hunts (0 when it searches or with one evader)."""
    a = state.assignment
    return a.hunting.get(state.ctx.me, 0) if a is not None else 0


def known_positions(state: AgentState) -> list[Point]:
    """Where the other hunted evaders were last seen (their laser returns are not building)."""
    return [h.evader.position for h in state.hunts if h.evader.position is not None]
