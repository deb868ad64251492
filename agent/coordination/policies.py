"""Pursuit policies on the evader belief, switchable by ``config.game.policy``.

Every pursuer runs the same function on the same inputs (the shared belief and the poses the
team published), computes every pursuer's target and takes its own row, so the team agrees
without a leader; decisions are taken every second while tracking and every two seconds
while searching (the caller's cadence). The search ``score`` is the predicted belief
Gaussian-weighted over about a metre around each cell (:func:`search.score`): what a pursuer
standing there would look at. Every target that stands for the evader (q*_{k+1}, eq. 7) is
the arg-max refined to sub-cell precision (:func:`belief.most_likely`).

* ``frontier`` (baseline, :mod:`frontier`): the nearest unclaimed frontier of the team map
  while searching, straight pursuit while tracking.
* ``global-max`` (Vidal et al. 2002): every pursuer heads for the arg-max of the predicted
  belief over the whole map (the same cell for all, so the team bunches).
* ``local-max`` (Vidal et al. 2002): each pursuer heads for the arg-max of the predicted
  belief over its own neighbourhood, the cells within :data:`LOCAL_WINDOW_M` of path length
  (ours: Vidal's one-step reachable set, scaled to our 0.4 m cells and decision period).
  Ties (a flat belief) go to a cell at least half the window away, most nearly straight
  ahead (ours).
  Both baselines use a point sensor model, as Vidal et al.'s definitions do.
* ``improved-global-max`` (the paper, eq. 7-10): the predicted evader position
  q*_{k+1} = arg-max of the predicted belief (eq. 7). While the evader is tracked, the pursuer
  nearest q* (path length; the paper's i*) heads for its point of the circle C around q*_{k+1}
  (eq. 10), with theta* the bearing from q* to that pursuer, so the straight segment to it is
  the shortest way into the safe region. The prediction uses the evader's estimated velocity
  (the v^e of the paper's evader state, eq. 3), over the pursuer's time to get there, at most
  :data:`LEAD_S` (ours: the paper does not give the horizon). Ours, where the paper says
  nothing of the other pursuers: each of them that can get ahead of the evader on its escape
  route waits for it there (:mod:`intercept`), the rest head for their own points of C too.
  While searching, the pursuers' desired positions maximise the summed probability of eq. (8)
  under the paper's constraint that two vehicles cannot occupy the same cell: the n_p best
  modes of the score at least :data:`MODE_SEPARATION_M` apart, handed out greedily, best mode
  to the nearest free pursuer (ours: the paper does not say how eq. 8 is solved).
* ``assigned-global-max`` (ours, `algorithms.md` 1.5): the same modes while searching, and
  n_p evenly spaced points of C while tracking, around the predicted position as above, one
  slot ahead of the evader when it moves (so someone cuts it off) or else on the side of the
  pursuer nearest to q*; both assigned by the Hungarian method (``linear_sum_assignment``) on
  path length over the belief cells, with a bonus for keeping the previous assignment
  (hysteresis).

Both of the paper's policies (not the baselines, which keep Vidal et al.'s definitions) search
with a hiding prior until the evader is first detected (ours): an evader that hides from the
team hides far from where the team starts, so the search score is weighted by
exp(d / HIDE_SCALE_M) of the path length d from the nearest start position
(:func:`search.score`). Start positions are the team's positions at its first decision, kept
in :attr:`Decision.origin`; a fixed reference, so the weight does not recede as the pursuers
advance. After the first detection the belief alone drives the search.

C is drawn with radius ``aim * r_s`` (aim = :data:`CAPTURE_AIM`, ours) so that arriving at the
point means d <= r_s despite estimation noise: the paper asks for "a certain location that
lies in the safe region". q* comes from 0.4 m cells whose centres keep off the walls, so by an
evader in a corner it sits up to a few decimetres short of the evader, on the pursuer's side;
with aim = 0.5 the point of C still lies within r_s of the evader.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import dijkstra

from agent.config import GameConfig
from agent.coordination import intercept
from agent.coordination.frontier import frontier_targets
from agent.coordination.pursuit import capture_point, circle_slots
from agent.coordination.search import search_modes
from agent.estimation import belief as bel
from agent.estimation.belief import BeliefGrid
from agent.maps.frontiers import frontiers
from agent.maps.planning import PlanningGrid
from agent.types import Point, RobotId

LOCAL_WINDOW_M = 2.0
CAPTURE_AIM = 0.5
MASS_WEIGHT_M = 3.0
KEEP_BONUS_M = 2.0
SNAP_M = 1.5
LEAD_S = 2.0
MOVING_MPS = 0.15


@dataclass(frozen=True, slots=True)
class Decision:
    """A team decision as one pursuer computed it.

    ``targets``/``roles`` hold every pursuer's destination and role (``searcher``, ``chaser``,
    ``interceptor``); ``evader`` is q*_{k+1} while tracking; ``slots`` the points of C in use;
    ``keys`` the assignment to remember (slot index, or the mode cell) for hysteresis;
    ``phi_rad`` the angle of slot 0; ``origin`` where each pursuer was at its first decision
    (the team's start poses) and ``hunted`` whether the evader has been detected since.
    """

    policy: str
    tracking: bool
    targets: dict[RobotId, Point]
    roles: dict[RobotId, str]
    evader: Point | None = None
    slots: tuple[Point, ...] = ()
    keys: dict[RobotId, int] | None = None
    phi_rad: float = 0.0
    origin: dict[RobotId, Point] = field(default_factory=dict)
    hunted: bool = False
    # the hiding prior's path lengths from ``origin`` on ``hiding_cells``: computed once per
    # belief grid (one multi-source search), not per decision and pursuer
    hiding: NDArray[np.float64] | None = field(default=None, compare=False, repr=False)
    hiding_cells: BeliefGrid | None = field(default=None, compare=False, repr=False)


def decide(
    game: GameConfig,
    bg: BeliefGrid,
    predicted: NDArray[np.float64],
    team: dict[RobotId, Point],
    me: RobotId,
    *,
    tracking: bool,
    velocity: Point = (0.0, 0.0),
    previous: Decision | None = None,
    heading_rad: float = 0.0,
    planner: PlanningGrid | None = None,
) -> Decision:
    """Targets for the pursuers ``team`` (id -> position, m) under ``game.policy``.

    ``predicted`` is the belief predicted to the next decision instant (eq. 4); ``tracking``
    whether the evader was detected recently, ``velocity`` its estimated velocity (m/s);
    ``heading_rad`` is ``me``'s heading (local-max's tie-break). Only ``me``'s row is computed
    for local-max, every row for the others.
    """
    policy = game.policy
    origin = dict(previous.origin) if previous is not None else {}
    for rid in sorted(team):
        origin.setdefault(rid, team[rid])
    hunted = tracking or (previous is not None and previous.hunted)
    hiding = None
    if policy in ("improved-global-max", "assigned-global-max") and not hunted:
        cached = previous is not None and previous.hiding_cells is bg and previous.origin == origin
        if cached and previous is not None and previous.hiding is not None:
            hiding = previous.hiding
        else:
            hiding = bg.nearest_from([origin[rid] for rid in sorted(origin)])[0]
    if policy == "global-max":
        d = _global_max(bg, predicted, team, tracking)
    elif policy == "frontier":
        d = _frontier(bg, predicted, team, tracking, planner)
    elif policy == "local-max":
        d = _local_max(bg, predicted, team, tracking, me, heading_rad)
    elif policy == "improved-global-max":
        d = _improved(bg, predicted, team, tracking, velocity, game, hiding)
    elif policy == "assigned-global-max":
        d = _assigned(bg, predicted, team, tracking, velocity, game, previous, hiding)
    else:
        raise ValueError(f"unknown pursuit policy {policy!r}")
    cells = bg if hiding is not None else None
    d = replace(d, origin=origin, hunted=hunted, hiding=hiding, hiding_cells=cells)
    if tracking or previous is None or previous.tracking or policy == "frontier":
        return d  # (a frontier next to a reached one is a new target, not dithering)
    # search targets that moved less than SNAP_M stay put (ours: no dithering, fewer re-plans)
    old = previous.targets
    targets = {r: old[r] if r in old and math.dist(old[r], t) < SNAP_M else t for r, t in d.targets.items()}
    return replace(d, targets=targets)


def lead(evader: Point, velocity: Point, pursuer: Point, pursuer_speed_mps: float) -> Point:
    """The evader's position predicted at constant velocity over the time the pursuer needs
    to get to it (straight line), at most :data:`LEAD_S`."""
    tau = min(LEAD_S, math.dist(evader, pursuer) / pursuer_speed_mps)
    return evader[0] + velocity[0] * tau, evader[1] + velocity[1] * tau


def _frontier(
    bg: BeliefGrid,
    predicted: NDArray[np.float64],
    team: dict[RobotId, Point],
    tracking: bool,
    planner: PlanningGrid | None,
) -> Decision:
    """The nearest-frontier baseline (:mod:`frontier`); straight pursuit while tracking,
    global-max once no frontier is left (or without a planner)."""
    targets = None
    if not tracking and planner is not None:
        targets = frontier_targets(planner, frontiers(planner), team)
    if targets is None:
        return replace(_global_max(bg, predicted, team, tracking), policy="frontier")
    return Decision("frontier", False, targets, dict.fromkeys(team, "explorer"))


def _role(tracking: bool) -> str:
    return "chaser" if tracking else "searcher"


def _global_max(
    bg: BeliefGrid, predicted: NDArray[np.float64], team: dict[RobotId, Point], tracking: bool
) -> Decision:
    target = bel.most_likely(bg, predicted)
    return Decision(
        "global-max", tracking, dict.fromkeys(team, target), dict.fromkeys(team, _role(tracking)),
        target if tracking else None,
    )


def _local_max(
    bg: BeliefGrid,
    predicted: NDArray[np.float64],
    team: dict[RobotId, Point],
    tracking: bool,
    me: RobotId,
    heading_rad: float,
) -> Decision:
    here = team[me]
    d = np.asarray(dijkstra(bg.graph, directed=True, indices=bg.node_at(*here), limit=LOCAL_WINDOW_M))
    window = np.flatnonzero(np.isfinite(d))
    values = predicted[window]
    top = float(values.max())
    best_cells = window[values >= top * (1.0 - 1e-6)]
    dx, dy = bg.node_x_m[best_cells] - here[0], bg.node_y_m[best_cells] - here[1]
    ahead = np.cos(np.arctan2(dy, dx) - heading_rad)
    far = np.hypot(dx, dy) > 0.5 * LOCAL_WINDOW_M
    best = int(best_cells[np.argmax(ahead + far)])
    target = bg.xy(best)
    return Decision("local-max", tracking, {me: target}, {me: _role(tracking)})


def _improved(
    bg: BeliefGrid,
    predicted: NDArray[np.float64],
    team: dict[RobotId, Point],
    tracking: bool,
    velocity: Point,
    game: GameConfig,
    hiding: NDArray[np.float64] | None,
) -> Decision:
    ids = sorted(team)
    if tracking:
        dist = bg.distances_from([team[rid] for rid in ids])
        return _improved_tracking(bg, bel.most_likely(bg, predicted), ids, team, dist, velocity, game)
    found, _ = search_modes(bg, predicted, len(ids), hiding)
    free = list(range(len(ids)))
    chosen: dict[RobotId, Point] = {}
    keys: dict[RobotId, int] = {}
    for m, k in zip(found, _nearest_free(bg, [team[rid] for rid in ids], found), strict=False):
        free.remove(k)
        chosen[ids[k]], keys[ids[k]] = bg.xy(m), m
    for k in free:  # fewer modes than pursuers: the rest share the best one
        m = found[0] if found else bg.node_at(*team[ids[k]])
        chosen[ids[k]], keys[ids[k]] = bg.xy(m), m
    return Decision("improved-global-max", False, chosen, dict.fromkeys(ids, "searcher"), keys=keys)


def _nearest_free(bg: BeliefGrid, points: list[Point], modes: list[int]) -> list[int]:
    """Greedy assignment in mode order: each mode takes the nearest pursuer (path length) not
    taken yet, one per mode while pursuers last; a mode no free pursuer reaches takes the
    lowest free index. One multi-source search from the free pursuers, repeated only when a
    mode's nearest pursuer was taken by an earlier mode (rare: the team is spread out), where
    per-pursuer rows cost a search per pursuer on every decision of every pursuer."""
    taken: list[int] = []
    pool: list[int] = []  # the pursuers ``near`` refers to (a superset of the free ones)
    near: NDArray[np.intp] | None = None
    for m in modes[: len(points)]:
        if near is None or near[m] < 0 or pool[int(near[m])] in taken:
            pool = [i for i in range(len(points)) if i not in taken]
            near = bg.nearest_from([points[i] for i in pool])[1]
        taken.append(pool[int(near[m])] if near[m] >= 0 else pool[0])
    return taken


def _improved_tracking(
    bg: BeliefGrid,
    q: Point,
    ids: list[RobotId],
    team: dict[RobotId, Point],
    dist: NDArray[np.float64],
    velocity: Point,
    game: GameConfig,
) -> Decision:
    """Eq. (10) for the pursuer nearest q* (path length) and for every pursuer that cannot get
    ahead of the evader; the others cut it off (:mod:`intercept`, ours)."""
    qn = bg.node_at(*q)
    nearest = min(range(len(ids)), key=lambda i: (dist[i, qn], i))
    ratio = game.evader_speed_mps / game.pursuer_speed_mps
    esc = intercept.escape(bg, q, dist[[nearest]], ratio)
    targets: dict[RobotId, Point] = {}
    roles: dict[RobotId, str] = {}
    for i, rid in enumerate(ids):
        node = None if i == nearest or esc is None else intercept.intercept(esc, dist[i], ratio)
        if node is None:
            targets[rid], roles[rid] = _on_c(q, team[rid], velocity, game), "chaser"
        else:
            targets[rid], roles[rid] = bg.xy(node), "interceptor"
    slots = tuple(targets[rid] for rid in ids if roles[rid] == "chaser")
    return Decision("improved-global-max", True, targets, roles, q, slots)


def _on_c(q: Point, pursuer: Point, velocity: Point, game: GameConfig) -> Point:
    """Eq. (10): the pursuer's point of C around its prediction of q*_{k+1}."""
    ahead = lead(q, velocity, pursuer, game.pursuer_speed_mps)
    return capture_point(ahead, pursuer, CAPTURE_AIM * game.capture_radius_m)


def _assigned(
    bg: BeliefGrid,
    predicted: NDArray[np.float64],
    team: dict[RobotId, Point],
    tracking: bool,
    velocity: Point,
    game: GameConfig,
    previous: Decision | None,
    hiding: NDArray[np.float64] | None,
) -> Decision:
    ids = sorted(team)
    dist = bg.distances_from([team[rid] for rid in ids])
    keep = previous is not None and previous.policy == "assigned-global-max" and previous.tracking == tracking
    prev_keys = previous.keys if keep and previous is not None and previous.keys is not None else {}
    if tracking:
        q = bel.most_likely(bg, predicted)
        qn = bg.node_at(*q)
        nearest = min(range(len(ids)), key=lambda i: (dist[i, qn], i))
        c = lead(q, velocity, team[ids[nearest]], game.pursuer_speed_mps)
        if math.hypot(*velocity) > MOVING_MPS:
            phi = math.atan2(velocity[1], velocity[0])
        else:
            px, py = team[ids[nearest]]
            phi = math.atan2(py - c[1], px - c[0])
        slots = circle_slots(c, CAPTURE_AIM * game.capture_radius_m, len(ids), phi)
        cols = [bg.node_at(*s) for s in slots]
        cost = dist[:, cols].copy()
        for i, rid in enumerate(ids):
            if rid in prev_keys:
                cost[i, prev_keys[rid]] -= KEEP_BONUS_M
        rows, assigned = linear_sum_assignment(_finite(cost))
        targets = {ids[i]: slots[j] for i, j in zip(rows, assigned, strict=True)}
        roles = {ids[i]: "chaser" if i == nearest else "interceptor" for i in rows}
        keys = {ids[i]: int(j) for i, j in zip(rows, assigned, strict=True)}
        return Decision("assigned-global-max", True, targets, roles, q, tuple(slots), keys, phi)
    found, s = search_modes(bg, predicted, len(ids), hiding)
    if not found:
        found = [int(np.argmax(s))]
    while len(found) < len(ids):  # fewer modes than pursuers: the best one takes the rest
        found.append(found[0])
    mass = np.maximum(s[found], 1e-12)
    cost = dist[:, found] - MASS_WEIGHT_M * np.log(mass / mass.max())[None, :]
    for i, rid in enumerate(ids):
        if rid in prev_keys:
            px, py = bg.xy(prev_keys[rid])
            for j, m in enumerate(found):
                if math.hypot(bg.node_x_m[m] - px, bg.node_y_m[m] - py) < KEEP_BONUS_M:
                    cost[i, j] -= KEEP_BONUS_M
    rows, assigned = linear_sum_assignment(_finite(cost))
    targets = {ids[i]: bg.xy(found[j]) for i, j in zip(rows, assigned, strict=True)}
    keys = {ids[i]: int(found[j]) for i, j in zip(rows, assigned, strict=True)}
    return Decision("assigned-global-max", False, targets, dict.fromkeys(ids, "searcher"), keys=keys)


def _finite(cost: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unreachable pairs (inf path length) cost more than any reachable one."""
    ok = np.isfinite(cost)
    big = (float(np.abs(cost[ok]).max()) if ok.any() else 0.0) * 10.0 + 1e6
    return np.where(ok, cost, big)


def follow(
    previous: Decision,
    bg: BeliefGrid,
    belief: NDArray[np.float64],
    team: dict[RobotId, Point],
    game: GameConfig,
    velocity: Point = (0.0, 0.0),
) -> Decision:
    """Between decisions while tracking: move the targets with the evader estimate of the
    latest ``belief`` (and its velocity), keeping the roles and the assignment (no path lengths
    needed, so it runs on every new camera frame)."""
    q = bel.most_likely(bg, belief)
    if previous.policy in ("global-max", "frontier"):
        return replace(previous, targets=dict.fromkeys(previous.targets, q), evader=q)
    if previous.policy == "improved-global-max":
        targets = {
            rid: _on_c(q, team[rid], velocity, game) if role == "chaser" else previous.targets[rid]
            for rid, role in previous.roles.items()
            if rid in team
        }
        on_c = tuple(t for rid, t in targets.items() if previous.roles[rid] == "chaser")
        return replace(previous, targets=targets, evader=q, slots=on_c)
    if previous.policy == "assigned-global-max" and previous.keys is not None:
        chaser = next((rid for rid, role in previous.roles.items() if role == "chaser" and rid in team), None)
        c = lead(q, velocity, team[chaser], game.pursuer_speed_mps) if chaser is not None else q
        slots = circle_slots(c, CAPTURE_AIM * game.capture_radius_m, len(previous.slots), previous.phi_rad)
        targets = {rid: slots[k] for rid, k in previous.keys.items()}
        return replace(previous, targets=targets, evader=q, slots=tuple(slots))
    return previous
