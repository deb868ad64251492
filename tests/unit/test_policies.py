"""Pursuit policies pick their documented targets; evasion policies behave as documented."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.config import GameConfig, load_config
from agent.coordination import evasion, intercept, policies, search
from agent.coordination.policies import CAPTURE_AIM
from agent.core.state import Inputs, build_context, initial_state
from agent.core.step import step
from agent.estimation import belief as bel
from agent.maps.grid import OCCUPIED, OccupancyGrid
from agent.maps.planning import build_planning_grid
from agent.protocol.messages import RobotState
from agent.types import Odometry, Pose2, RobotId, Role
from tests.worlds import disc_ahead

P1, P2, P3 = (RobotId(Role.PURSUER, i) for i in (1, 2, 3))
E0 = RobotId(Role.EVADER, 0)
GAME = load_config(None).game
R_S = GAME.capture_radius_m


def game(policy: str) -> GameConfig:
    return dataclasses.replace(GAME, policy=policy)


def room(w_m: float = 12.0, h_m: float = 6.0, wall_x_m: float | None = None) -> OccupancyGrid:
    """A walled w x h m room (0.05 m cells, origin at 0), optionally split by a wall at x with
    a 1 m door at its top."""
    res = 0.05
    data = np.zeros((round(h_m / res), round(w_m / res)), dtype=np.int8)
    data[[0, -1], :] = OCCUPIED
    data[:, [0, -1]] = OCCUPIED
    if wall_x_m is not None:
        c = round(wall_x_m / res)
        data[: round((h_m - 1.5) / res), c] = OCCUPIED
    return OccupancyGrid(data, res, 0.0, 0.0)


GRID = room()
PLANNER = build_planning_grid(GRID, 0.26, 0.12, 0.2, seeds=[(6.0, 3.0)])
CELLS = bel.build_belief_grid(GRID, PLANNER, 0.4)


def bumps(*spec: tuple[float, float, float]) -> np.ndarray:
    """A belief made of point masses (x, y, mass) on top of a tiny uniform floor."""
    p = np.full(CELLS.n_nodes, 1e-9)
    for x, y, m in spec:
        p[CELLS.node_at(x, y)] += m
    return p / p.sum()


A, B = (2.2, 3.0), (9.8, 3.0)
TWO = bumps((*A, 0.6), (*B, 0.4))


def near(p: tuple[float, float], q: tuple[float, float], tol: float = 0.3) -> bool:
    return math.dist(p, q) < tol


def test_global_max_sends_everyone_to_the_maximum() -> None:
    team = {P1: (5.0, 3.0), P2: (9.0, 3.0)}
    d = policies.decide(game("global-max"), CELLS, TWO, team, P2, tracking=False)
    assert near(d.targets[P1], A) and near(d.targets[P2], A)


def test_local_max_climbs_the_local_neighbourhood() -> None:
    """A pursuer 1 m from the smaller bump goes there, not to the global maximum."""
    d = policies.decide(game("local-max"), CELLS, TWO, {P1: (8.8, 3.0), P2: (5.0, 3.0)}, P1, tracking=False)
    assert near(d.targets[P1], B) and set(d.targets) == {P1}


def test_local_max_breaks_ties_straight_ahead() -> None:
    """On a flat belief, local-max goes on in the direction it faces."""
    flat = bel.uniform(CELLS).p
    d = policies.decide(game("local-max"), CELLS, flat, {P1: (6.0, 3.0)}, P1, tracking=False, heading_rad=0.0)
    tx, ty = d.targets[P1]
    assert tx > 6.9 and abs(ty - 3.0) < 0.8


def test_improved_global_max_search_spreads_over_modes() -> None:
    """Eq. (8): two pursuers take the two modes, the best one going to the nearer pursuer."""
    team = {P1: (10.5, 3.0), P2: (1.5, 3.0)}
    d = policies.decide(game("improved-global-max"), CELLS, TWO, team, P1, tracking=False)
    assert near(d.targets[P2], A) and near(d.targets[P1], B)
    assert d.roles == {P1: "searcher", P2: "searcher"}


def test_improved_global_max_tracking_targets_capture_points() -> None:
    """Eq. (7), (10): pursuers that cannot get ahead of the evader head for the point of C
    around q* facing them."""
    e = (6.0, 3.0)
    p = bel.observe_detection(CELLS, bel.uniform(CELLS).p, e, (0.0025, 0.0, 0.0, 0.0025))
    team = {P1: (2.0, 3.0), P2: (3.0, 6.0 - 3.0 * 0.5)}
    d = policies.decide(game("improved-global-max"), CELLS, p, team, P1, tracking=True)
    r = CAPTURE_AIM * R_S
    assert d.evader is not None and near(d.evader, e, 0.1)
    assert d.roles == {P1: "chaser", P2: "chaser"}
    assert near(d.targets[P1], (e[0] - r, e[1]), 0.12)
    ux, uy = team[P2][0] - e[0], team[P2][1] - e[1]
    n = math.hypot(ux, uy)
    assert near(d.targets[P2], (e[0] + r * ux / n, e[1] + r * uy / n), 0.12)
    assert r < R_S


@pytest.mark.parametrize("n", [2, 3])
def test_assigned_global_max_gives_distinct_slots_on_c(n: int) -> None:
    """Hungarian assignment: distinct, evenly spaced points of C; the pursuer nearest the
    evader keeps the slot on its own side; every pursuer computes the same assignment."""
    e = (6.0, 3.0)
    p = bel.observe_detection(CELLS, bel.uniform(CELLS).p, e, (0.0025, 0.0, 0.0, 0.0025))
    team = dict(list({P1: (3.0, 3.0), P2: (9.5, 4.0), P3: (6.0, 0.8)}.items())[:n])
    g = game("assigned-global-max")
    decisions = [policies.decide(g, CELLS, p, team, me, tracking=True) for me in team]
    d = decisions[0]
    assert all(x.targets == d.targets for x in decisions)
    targets = list(d.targets.values())
    assert len({(round(x, 3), round(y, 3)) for x, y in targets}) == n
    r = CAPTURE_AIM * R_S
    assert all(math.dist(t, d.evader) == pytest.approx(r, abs=1e-9) for t in targets)  # type: ignore[arg-type]
    angles = sorted(math.atan2(t[1] - d.evader[1], t[0] - d.evader[0]) for t in targets)  # type: ignore[index]
    gaps = np.diff([*angles, angles[0] + 2 * math.pi])
    assert np.allclose(gaps, 2 * math.pi / n)
    nearest = min(team, key=lambda rid: math.dist(team[rid], e))
    assert d.roles[nearest] == "chaser"
    assert math.dist(d.targets[nearest], team[nearest]) < math.dist(e, team[nearest])


def test_assigned_global_max_search_distinct_modes() -> None:
    """While searching, three pursuers get three distinct modes (Hungarian on path length)."""
    p = bumps((*A, 0.4), (*B, 0.35), (6.0, 5.0, 0.25))
    team = {P1: (10.5, 3.0), P2: (1.5, 3.0), P3: (6.0, 1.0)}
    d = policies.decide(game("assigned-global-max"), CELLS, p, team, P3, tracking=False)
    assert near(d.targets[P2], A) and near(d.targets[P1], B) and near(d.targets[P3], (6.0, 5.0))


def test_improved_and_assigned_intercept_a_moving_evader() -> None:
    """With the evader's velocity known, improved-global-max aims at where the evader will be
    when the pursuer gets there (at most LEAD_S ahead), and assigned-global-max puts a slot
    ahead of it for the pursuer coming from that side."""
    e, v = (6.0, 3.0), (0.4, 0.0)
    p = bel.observe_detection(CELLS, bel.uniform(CELLS).p, e, (0.0025, 0.0, 0.0, 0.0025))
    team = {P1: (3.0, 3.0), P2: (10.0, 3.0)}
    d = policies.decide(game("improved-global-max"), CELLS, p, team, P1, tracking=True, velocity=v)
    ahead = policies.lead(d.evader, v, team[P1], GAME.pursuer_speed_mps)  # type: ignore[arg-type]
    assert ahead[0] == pytest.approx(d.evader[0] + 0.4 * policies.LEAD_S)  # type: ignore[index]
    assert near(d.targets[P1], (ahead[0] - CAPTURE_AIM * R_S, 3.0), 0.12)
    a = policies.decide(game("assigned-global-max"), CELLS, p, team, P1, tracking=True, velocity=v)
    assert a.roles[P1] == "chaser" and a.roles[P2] == "interceptor"
    assert a.targets[P2][0] > a.targets[P1][0]  # the interceptor takes the slot ahead


def test_follow_moves_the_targets_with_the_evader() -> None:
    """Between decisions the capture points follow the evader estimate, roles unchanged."""
    team = {P1: (2.0, 3.0), P2: (10.0, 3.0)}
    p0 = bel.observe_detection(CELLS, bel.uniform(CELLS).p, (6.0, 3.0), None)
    d = policies.decide(game("assigned-global-max"), CELLS, p0, team, P1, tracking=True)
    p1 = bel.observe_detection(CELLS, bel.uniform(CELLS).p, (7.0, 3.5), None)
    f = policies.follow(d, CELLS, p1, team, game("assigned-global-max"))
    assert f.roles == d.roles and f.keys == d.keys
    assert f.evader is not None and near(f.evader, (7.0, 3.5), 0.15)
    assert all(math.dist(t, f.evader) == pytest.approx(CAPTURE_AIM * R_S) for t in f.targets.values())


def test_follow_keeps_interceptors_waiting_and_moves_chasers() -> None:
    """improved-global-max between decisions: the chaser's point of C follows the evader, an
    interceptor keeps its interception cell."""
    e = (5.0, 3.0)
    p0 = bel.observe_detection(CELLS, bel.uniform(CELLS).p, e, (0.0025, 0.0, 0.0, 0.0025))
    team = {P1: (1.5, 3.0), P2: (10.5, 3.0)}
    g = game("improved-global-max")
    d = policies.decide(g, CELLS, p0, team, P1, tracking=True)
    assert d.roles == {P1: "chaser", P2: "interceptor"}
    p1 = bel.observe_detection(CELLS, bel.uniform(CELLS).p, (6.0, 3.0), (0.0025, 0.0, 0.0, 0.0025))
    f = policies.follow(d, CELLS, p1, team, g)
    assert f.targets[P2] == d.targets[P2] and f.roles == d.roles
    assert f.evader is not None and math.dist(f.targets[P1], f.evader) == pytest.approx(CAPTURE_AIM * R_S)


def test_escape_route_and_interception() -> None:
    """Running from a chaser, the evader's escape point is the far end of the room, which it
    reaches first; the chaser has no interception point, a pursuer beyond the evader cuts
    the route off between the two; an evader surrounded has no escape."""
    e, behind, beyond = (5.0, 3.0), (1.5, 3.0), (10.5, 3.0)
    ratio = GAME.evader_speed_mps / GAME.pursuer_speed_mps
    lone = CELLS.distances_from([behind])
    esc = intercept.escape(CELLS, e, lone, ratio)
    assert esc is not None
    ex, _ = CELLS.xy(esc.node)
    assert ex > 10.0  # the far end of the room, away from the chaser
    assert esc.d_evader[esc.node] / ratio + intercept.ESCAPE_MARGIN_M < lone[0, esc.node]
    assert intercept.intercept(esc, lone[0], ratio) is None
    other = CELLS.distances_from([beyond])[0]
    cut = intercept.intercept(esc, other, ratio)
    assert cut is not None and esc.route[cut]
    x, _ = CELLS.xy(cut)
    assert e[0] < x < beyond[0]
    assert other[cut] * ratio + intercept.INTERCEPT_MARGIN_M < esc.d_evader[cut]
    cornered = CELLS.distances_from([(4.0, 3.0), (6.0, 3.0), (5.0, 1.0), (5.0, 5.0)])
    assert intercept.escape(CELLS, e, cornered, ratio) is None


@pytest.mark.parametrize("policy", ["improved-global-max", "assigned-global-max"])
def test_paper_policies_search_far_from_the_start_first(policy: str) -> None:
    """Before the first detection the paper's policies weight the search by the hiding prior:
    a small bump of belief next to the team's start loses to the far end of the room, which
    global-max ignores; the reference stays at the start as the team moves; once the evader
    has been detected the prior is gone and the bump gets a pursuer."""
    flat = bel.uniform(CELLS).p
    p = 0.95 * flat + 0.05 * bumps((2.5, 3.0, 1.0))
    team = {P1: (1.5, 2.5), P2: (1.5, 3.5)}
    d = policies.decide(game(policy), CELLS, p, team, P1, tracking=False)
    assert d.origin == team and not d.hunted
    assert all(t[0] > 10.0 for t in d.targets.values())
    gm = policies.decide(game("global-max"), CELLS, p, team, P1, tracking=False)
    assert near(gm.targets[P1], (2.5, 3.0))
    assert search.score(CELLS, p)[CELLS.node_at(2.5, 3.0)] > search.score(CELLS, p)[CELLS.node_at(10.6, 1.4)]
    moved = {P1: (3.0, 2.5), P2: (3.0, 3.5)}
    again = policies.decide(game(policy), CELLS, p, moved, P1, tracking=False, previous=d)
    assert again.origin == team
    seen = policies.decide(game(policy), CELLS, p, moved, P1, tracking=True, previous=again)
    after = policies.decide(game(policy), CELLS, p, team, P1, tracking=False, previous=seen)
    assert after.hunted and any(near(t, (2.6, 3.0)) for t in after.targets.values())


# ---------------------------------------------------------------- evasion

SPLIT = room(12.0, 6.0, wall_x_m=6.0)
SPLIT_PLANNER = build_planning_grid(SPLIT, 0.26, 0.12, 0.2, seeds=[(3.0, 3.0)])
SPLIT_CELLS = bel.build_belief_grid(SPLIT, SPLIT_PLANNER, 0.4)


def test_flee_target_runs_away_from_the_pursuers() -> None:
    """A cell the evader reaches first, beyond it as seen from the pursuer: the far room's far
    side."""
    me, hunter = (4.0, 3.0), (1.0, 3.0)
    flee = evasion.flee_target(SPLIT_CELLS, me, [hunter], 0.8)
    d = SPLIT_CELLS.distances_from([me, hunter])
    n = SPLIT_CELLS.node_at(*flee)
    assert d[1, n] > d[0, n] + 3.0
    assert flee[0] > 9.0


def test_flee_target_never_lies_beyond_the_pursuers() -> None:
    """The hiding evader's target is in its own Voronoi region: with the pursuer between it and
    the far room, it stays on its side of the pursuer instead of walking past it to the cell
    farthest from it."""
    me, hunter = (1.0, 3.0), (4.0, 3.0)
    t = evasion.flee_target(SPLIT_CELLS, me, [hunter], 0.8)
    d = SPLIT_CELLS.distances_from([me, hunter])
    farthest = SPLIT_CELLS.xy(int(np.argmax(np.where(np.isfinite(d[1]), d[1], -1.0))))
    assert farthest[0] > 9.0  # the farthest cell overall is past the pursuer ...
    assert t[0] < 4.0  # ... the target is not
    n = SPLIT_CELLS.node_at(*t)
    assert d[0, n] / 0.8 < d[1, n]


def test_smart_target_is_out_of_every_pursuers_sight() -> None:
    """The smart evader's destination is unseen by the pursuers (all-round, worst case): in
    the other room, behind the wall, out of sight of its door."""
    me, hunters = (8.0, 3.0), [(9.0, 1.0), (10.5, 5.0)]
    t = evasion.smart_target(SPLIT_CELLS, me, hunters, 0.8, 8.0)
    seen = evasion.seen_by(SPLIT_CELLS, hunters, 8.0)
    assert not seen[SPLIT_CELLS.node_at(*t)] and t[0] < 6.0
    assert seen[SPLIT_CELLS.node_at(9.0, 3.0)] and not seen.all()


def evader_state(policy: str, sensing: str = "team"):  # type: ignore[no-untyped-def]
    cfg = load_config(None, game={"evader_policy": policy, "map": "corridor", "evader_sensing": sensing})
    from agent.maps.loader import load_map

    grid = load_map("corridor")
    return initial_state(build_context(E0, cfg, grid, Pose2(20.0, 11.0, 0.0), seed=5))


def odo(t: float, x: float, y: float) -> Odometry:
    return Odometry(t, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, truth=Pose2(x, y, 0.0))


def test_static_evader_stays_put() -> None:
    s = evader_state("static")
    hunter = RobotState(P1, 0.1, Pose2(19.0, 11.0, 0.0), 0.5, 0.0, "pursue")
    s, out = step(s, Inputs(odometry=(odo(0.1, 20.0, 11.0),), messages=(hunter,)), 0.1)
    assert out.command == (0.0, 0.0) and s.phase == "idle"


def test_random_evader_wanders_reproducibly_ignoring_pursuers() -> None:
    a, b = evader_state("random"), evader_state("random")
    far = RobotState(P1, 0.1, Pose2(2.0, 7.0, 0.0), 0.0, 0.0, "search")
    near_ = RobotState(P1, 0.1, Pose2(18.5, 11.0, 0.0), 0.5, 0.0, "pursue")
    a, _ = step(a, Inputs(odometry=(odo(0.1, 20.0, 11.0),), messages=(far,)), 0.1)
    b, _ = step(b, Inputs(odometry=(odo(0.1, 20.0, 11.0),), messages=(near_,)), 0.1)
    assert a.phase == b.phase == "wander" and a.nav.goal == b.nav.goal is not None


def test_limit_cycle_evader_hides_then_flees_in_danger() -> None:
    """Outside the danger distance it heads for the farthest free space; inside, it flees."""
    s = evader_state("limit-cycle")
    far = RobotState(P1, 0.1, Pose2(2.0, 7.0, 0.0), 0.0, 0.0, "search")
    s, _ = step(s, Inputs(odometry=(odo(0.1, 20.0, 11.0),), messages=(far,)), 0.1)
    assert s.phase == "hide" and s.nav.goal is not None and math.dist(s.nav.goal, (2.0, 7.0)) > 15.0
    near_ = RobotState(P1, 0.2, Pose2(18.0, 11.0, 0.0), 0.5, 0.0, "pursue")
    s, _ = step(s, Inputs(odometry=(odo(0.2, 20.0, 11.0),), messages=(near_,)), 0.2)
    assert s.phase == "flee" and s.nav.goal is not None and s.nav.goal[0] > 20.0


SPLIT = room(wall_x_m=6.0)
SPLIT_PLANNER = build_planning_grid(SPLIT, 0.26, 0.12, 0.2, seeds=[(3.0, 3.0)])
SPLIT_BG = bel.build_belief_grid(SPLIT, SPLIT_PLANNER, 0.4)


def test_one_multi_source_search_gives_the_nearest_pursuer_everywhere() -> None:
    """nearest_from is the row-wise minimum of distances_from, and says whose it is."""
    pts = [(1.0, 1.0), (5.0, 4.5), (9.0, 2.0), (11.0, 5.0)]
    rows = SPLIT_BG.distances_from(pts)
    d, which = SPLIT_BG.nearest_from(pts)
    assert d == pytest.approx(rows.min(axis=0))
    unique = np.sort(rows, axis=0)[1] - rows.min(axis=0) > 1e-9  # no tie for the nearest
    assert unique.sum() > 0.9 * SPLIT_BG.n_nodes
    assert np.array_equal(which[unique], rows.argmin(axis=0)[unique])
    twice = SPLIT_BG.nearest_from([pts[1], pts[1]])[1]  # two pursuers in one cell: the first
    assert set(np.unique(twice)) == {0}


def test_greedy_mode_assignment_matches_the_per_pursuer_rows() -> None:
    """The multi-source greedy assignment equals the old one from every pursuer's row."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        free = np.flatnonzero(SPLIT_BG.node_x_m > 0)
        pts = [SPLIT_BG.xy(int(n)) for n in rng.choice(free, 4, replace=False)]
        modes = [int(n) for n in rng.choice(free, 4, replace=False)]
        rows = SPLIT_BG.distances_from(pts)
        left, want = list(range(4)), []
        for m in modes:
            k = min(left, key=lambda i: (rows[i, m], i))
            left.remove(k)
            want.append(k)
        assert policies._nearest_free(SPLIT_BG, pts, modes) == want


def test_the_hiding_prior_is_computed_once_per_belief_grid() -> None:
    """Search decisions on one belief grid reuse the hiding path lengths; a rebuilt grid
    (a map that grew) gets its own."""
    team = {P1: (2.0, 1.0), P2: (3.0, 5.0)}
    igm = game("improved-global-max")
    first = policies.decide(igm, CELLS, TWO, team, P1, tracking=False)
    assert first.hiding is not None and first.hiding_cells is CELLS
    moved = {P1: (4.0, 2.0), P2: (3.0, 4.0)}
    again = policies.decide(igm, CELLS, TWO, moved, P1, tracking=False, previous=first)
    assert again.hiding is first.hiding
    rebuilt = bel.build_belief_grid(GRID, PLANNER, 0.4)
    other = policies.decide(igm, rebuilt, TWO, moved, P1, tracking=False, previous=again)
    assert other.hiding is not first.hiding and other.hiding_cells is rebuilt
    assert other.hiding == pytest.approx(first.hiding)  # same origins, same building


def test_laser_sensing_evader_flees_what_its_laser_tracks_not_the_team_bus() -> None:
    """The default evader senses for itself: a pursuer's shared state 2 m away says nothing to
    it, but a body its laser tracks coming at it inside the danger distance makes it flee."""
    s = evader_state("limit-cycle", sensing="laser")
    near_ = RobotState(P1, 0.1, Pose2(18.0, 11.0, 0.0), 0.5, 0.0, "pursue")
    s, _ = step(s, Inputs(odometry=(odo(0.1, 20.0, 11.0),), messages=(near_,)), 0.1)
    assert s.phase == "hide"  # the bus is not its sensor
    for k in range(1, 8):  # a body 3.5 m ahead closing at 0.5 m/s, seen at 5 Hz
        t = round(0.1 + 0.2 * k, 3)
        s, _ = step(s, Inputs(odometry=(odo(t, 20.0, 11.0),), scans=(disc_ahead(t, 3.5 - 0.1 * k),)), t)
    assert s.tracks.confirmed and s.phase == "flee"
    assert s.nav.goal is not None and s.nav.goal[0] < 20.0  # away from the body at x ~ 22.8
