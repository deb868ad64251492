"""Pursuit with several evaders (issue 18): who hunts which evader, and what the rest do.

Vidal et al. (2002, the paper's reference [10]) extend the probabilistic framework and
global-max to several evaders; the paper leaves it to future work. Each evader has its own
belief (:mod:`agent.core.evaders`); the probability that *some* evader is in a cell is
``1 - prod_k (1 - p_k)`` (:func:`union`, independent evaders).

``game.multi_policy``:

* ``union`` (the baseline): ``game.policy`` on the union of the active evaders' beliefs, as
  for one evader; with ``game.policy = global-max`` every pursuer heads for the union's
  arg-max (Vidal et al.'s global-max for several evaders).
* ``assign`` (ours): while no evader is tracked, ``game.policy``'s search on the union. Once
  evaders are tracked, pursuers are assigned to them by the Hungarian method
  (``linear_sum_assignment``) on travel time (path length over the belief cells / pursuer
  speed) to each evader's most likely position, one pursuer per tracked evader while pursuers
  last, with a bonus of :data:`KEEP_S` for keeping last decision's pairs (hysteresis, so the
  assignment does not flap between two evaders about as far). Each evader's pursuers play
  ``game.policy`` on its belief as a team of their own (for the paper's policies, the capture
  circle C of that evader: improved/assigned global-max per sub-team). Pursuers left over
  search the union of the beliefs of the evaders not tracked; when every active evader is
  tracked they join the evader they reach soonest. The caller re-decides when the set of
  tracked evaders changes (an evader found, lost or captured) and on its decision period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from agent.config import GameConfig
from agent.coordination import policies
from agent.coordination.policies import Decision
from agent.estimation import belief as bel
from agent.estimation.belief import BeliefGrid
from agent.maps.planning import PlanningGrid
from agent.types import Point, RobotId

KEEP_S = 4.0  # ours: a pursuer keeps its evader unless swapping saves the team this much travel (s)


@dataclass(frozen=True, slots=True)
class Assignment:
    """A team decision with several evaders as one pursuer computed it.

    ``hunting`` maps each assigned pursuer to the evader (its number) it hunts; ``subs`` each
    hunted evader's sub-team decision; ``search`` the decision of the pursuers left to search
    (None: none); ``tracked`` the evaders tracked and ``active`` the evaders not captured when
    it was made; ``decision`` all of it as one :class:`Decision` (every pursuer's target and
    role; ``evader`` the q* of the evader the deciding pursuer hunts).
    """

    hunting: dict[RobotId, int]
    subs: dict[int, Decision]
    search: Decision | None
    tracked: frozenset[int]
    active: frozenset[int]
    decision: Decision = field(compare=False)


def union(beliefs: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """The probability that some evader is in each cell, from each evader's (independent)."""
    miss = np.ones_like(beliefs[0])
    for p in beliefs:
        miss = miss * (1.0 - np.clip(p, 0.0, 1.0))
    return np.asarray(1.0 - miss, dtype=np.float64)


def assign(
    travel_s: NDArray[np.float64],
    ids: list[RobotId],
    evaders: list[int],
    previous: dict[RobotId, int],
    fill: bool,
    keep_s: float = KEEP_S,
    join_s: float = 0.0,
) -> dict[RobotId, int]:
    """Pursuer -> evader: the Hungarian method on ``travel_s`` (pursuers x evaders, s) less
    ``keep_s`` for the pairs of ``previous``: one pursuer per evader while pursuers last; the
    pursuers left over each join the evader they reach soonest (same bonus) with ``fill``, or
    when they reach it within ``join_s``."""
    cost = np.array(travel_s, dtype=np.float64)
    for i, rid in enumerate(ids):
        if rid in previous and previous[rid] in evaders:
            cost[i, evaders.index(previous[rid])] -= keep_s
    cost = _finite(cost)
    rows, cols = linear_sum_assignment(cost)
    out = {ids[i]: evaders[j] for i, j in zip(rows, cols, strict=True)}
    for i, rid in enumerate(ids):
        j = int(np.argmin(cost[i]))
        if rid not in out and (fill or cost[i, j] <= join_s):
            out[rid] = evaders[j]
    return out


def _finite(cost: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unreachable pairs (inf travel) cost more than any reachable one."""
    ok = np.isfinite(cost)
    big = (float(np.abs(cost[ok]).max()) if ok.any() else 0.0) * 10.0 + 1e6
    return np.where(ok, cost, big)


def decide(
    game: GameConfig,
    bg: BeliefGrid,
    predicted: dict[int, NDArray[np.float64]],
    team: dict[RobotId, Point],
    me: RobotId,
    tracked: dict[int, Point],
    previous: Assignment | None = None,
    heading_rad: float = 0.0,
    planner: PlanningGrid | None = None,
) -> Assignment:
    """The team's decision on the active evaders' predicted beliefs ``predicted`` (evader
    number -> belief predicted to the next decision), ``tracked`` the tracked ones' velocities
    (m/s), under ``game.multi_policy`` (module docstring)."""
    active = frozenset(predicted)
    seen = frozenset(tracked)
    prev_search = previous.search if previous is not None else None
    prev_subs = previous.subs if previous is not None else {}
    if game.multi_policy == "union" or not seen:
        p_all = union([predicted[k] for k in sorted(predicted)])
        velocity = _nearest_velocity(bg, p_all, predicted, tracked)
        search = policies.decide(
            game, bg, p_all, team, me, tracking=bool(seen), velocity=velocity,
            previous=prev_search, heading_rad=heading_rad, planner=planner,
        )
        return Assignment({}, {}, search, seen, active, search)
    ids = sorted(team)
    order = sorted(seen)
    where = {k: bel.most_likely(bg, predicted[k]) for k in order}
    dist = bg.distances_from([team[r] for r in ids])
    cols = [bg.node_at(*where[k]) for k in order]
    travel = dist[:, cols] / game.pursuer_speed_mps
    before = previous.hunting if previous is not None else {}
    hunting = assign(travel, ids, order, before, fill=seen == active, join_s=game.multi_join_s)
    subs: dict[int, Decision] = {}
    for k in order:
        sub = {r: team[r] for r in ids if hunting.get(r) == k}
        if not sub:
            continue
        subs[k] = policies.decide(
            game, bg, predicted[k], sub, me if me in sub else min(sub), tracking=True,
            velocity=tracked[k], previous=prev_subs.get(k), heading_rad=heading_rad, planner=planner,
        )
    searchers = {r: team[r] for r in ids if r not in hunting}
    rest: Decision | None = None
    if searchers:
        p_rest = union([predicted[k] for k in sorted(active - seen)])
        rest = policies.decide(
            game, bg, p_rest, searchers, me if me in searchers else min(searchers), tracking=False,
            previous=prev_search, heading_rad=heading_rad, planner=planner,
        )
    return Assignment(hunting, subs, rest, seen, active, combined(game, subs, rest, hunting, me))


def combined(
    game: GameConfig,
    subs: dict[int, Decision],
    search: Decision | None,
    hunting: dict[RobotId, int],
    me: RobotId,
) -> Decision:
    """The sub-team decisions as one: every pursuer's target and role; q* of ``me``'s evader."""
    targets: dict[RobotId, Point] = {}
    roles: dict[RobotId, str] = {}
    parts = [search] if search is not None else []
    for d in [*parts, *(subs[k] for k in sorted(subs))]:
        targets.update(d.targets)
        roles.update(d.roles)
    mine = subs.get(hunting[me]) if me in hunting else None
    evader = mine.evader if mine is not None else None
    slots = mine.slots if mine is not None else ()
    origin = search.origin if search is not None else {}
    return Decision(game.policy, bool(subs), targets, roles, evader, slots, origin=origin, hunted=True)


def follow(
    a: Assignment,
    game: GameConfig,
    bg: BeliefGrid,
    beliefs: dict[int, NDArray[np.float64]],
    team: dict[RobotId, Point],
    velocities: dict[int, Point],
    me: RobotId,
) -> Assignment:
    """Between decisions: each hunted evader's targets moved with its latest belief
    (:func:`policies.follow`), the assignment kept."""
    if not a.subs or game.multi_policy == "union":
        if a.search is not None and a.search.tracking:
            p_all = union([beliefs[k] for k in sorted(beliefs)])
            d = policies.follow(a.search, bg, p_all, team, game, (0.0, 0.0))
            return replace(a, search=d, decision=d)
        return a
    subs = {
        k: policies.follow(d, bg, beliefs[k], team, game, velocities.get(k, (0.0, 0.0)))
        if k in beliefs else d
        for k, d in a.subs.items()
    }
    return replace(a, subs=subs, decision=combined(game, subs, a.search, a.hunting, me))


def _nearest_velocity(
    bg: BeliefGrid,
    p_all: NDArray[np.float64],
    predicted: dict[int, NDArray[np.float64]],
    tracked: dict[int, Point],
) -> Point:
    """The velocity of the tracked evader most likely at the union's arg-max (none: zero)."""
    if not tracked:
        return (0.0, 0.0)
    q = bel.most_likely(bg, p_all)
    k = min(tracked, key=lambda j: (math.dist(q, bel.most_likely(bg, predicted[j])), j))
    return tracked[k]
