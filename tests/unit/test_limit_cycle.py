"""Limit cycles (eq. 11-19), the dynamic role rule, and pursuers avoiding each other in lock-step."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from agent.config import load_config
from agent.coordination.policies import Decision
from agent.navigation import limit_cycle as lc
from agent.navigation.limit_cycle import Mover
from agent.types import Pose2, RobotId, Role
from sim_agent.run.lockstep import LockstepGame
from sim_agent.world.simulator import integrate_unicycle

P1, P2, P3 = (RobotId(Role.PURSUER, i) for i in (1, 2, 3))


def test_direction_from_the_sign_of_rho() -> None:
    """Eq. (16)-(17): an obstacle right of the way (rho > 0) is passed clockwise, one on the
    left counter-clockwise; inside the dead band the previous choice holds."""
    assert lc.rho((0.0, 0.0), (10.0, 0.0), (5.0, -1.0)) == pytest.approx(1.0)
    assert lc.choose_sigma(lc.rho((0.0, 0.0), (10.0, 0.0), (5.0, -1.0))) == 1
    assert lc.choose_sigma(lc.rho((0.0, 0.0), (10.0, 0.0), (5.0, 1.0))) == -1
    assert lc.choose_sigma(0.05, previous=-1) == -1
    assert lc.choose_sigma(0.05) == 1
    # sigma = +1 really turns clockwise: at (r, 0) the flow points to -y
    fx, fy = lc.field(1.0, 0.0, 1, 1.0, 1.0)
    assert fx == pytest.approx(0.0) and fy < 0.0


@pytest.mark.parametrize("start", [(0.05, 0.0), (0.3, 0.4), (3.0, 0.0), (-2.0, 4.0)])
def test_flow_converges_to_the_cycle_from_inside_and_outside(start: tuple[float, float]) -> None:
    """Eq. (13): V = x^2 + y^2 grows inside the circle and shrinks outside, so the flow ends on
    the cycle of radius r."""
    r, x, y = 0.8, *start
    v0 = x * x + y * y
    for k in range(4000):
        fx, fy = lc.field(x, y, 1, r, 0.5 / r)
        vdot = 2.0 * (x * fx + y * fy)
        if k == 0:
            assert (vdot > 0.0) == (v0 < r * r)
        x, y = x + 0.01 * fx, y + 0.01 * fy
    assert math.hypot(x, y) == pytest.approx(r, rel=0.02)


def test_unicycle_controller_circles_a_moving_centre_within_limits() -> None:
    """Eq. (19) on the kinematics of eq. (2): the robot settles on the cycle around a centre
    moving at 0.2 m/s, with |v| and |w| within the Pioneer's limits."""
    pose, centre, u = Pose2(3.0, 0.0, math.pi / 2), (0.0, 0.0), (0.2, 0.0)
    r, v_max, w_max = 0.8, 0.5, math.radians(100.0)
    dists = []
    for k in range(600):
        v, w = lc.control(pose, centre, u, -1, r, v_max, w_max)
        assert 0.0 <= v <= v_max and abs(w) <= w_max + 1e-12
        pose = integrate_unicycle(pose, v, w, 0.05)
        centre = (centre[0] + u[0] * 0.05, centre[1] + u[1] * 0.05)
        if k > 300:
            dists.append(math.dist((pose.x_m, pose.y_m), centre))
    assert min(dists) > 0.65 and max(dists) < 0.95


@pytest.mark.parametrize(
    ("rel", "sigma"), [((0.3, 0.2), 1), ((1.5, -0.4), -1), ((-0.7, 0.9), 1), ((0.0, 2.5), -1)]
)
def test_eq19_turn_rate_matches_finite_differences(rel: tuple[float, float], sigma: int) -> None:
    """Eq. (19): facing along the flow, the commanded turn rate is the rate at which the
    desired heading turns as the robot moves with the flow (and with a moving centre, with
    f + u), computed here by finite differences of :func:`limit_cycle.heading`; the field's
    Jacobian agrees with finite differences of the field."""
    r, v_max, h = 0.8, 0.5, 1e-6
    lam = v_max / r
    j = lc._field_jacobian(rel[0], rel[1], sigma, r, lam)
    for k, (dx, dy) in enumerate(((h, 0.0), (0.0, h))):
        fp = lc.field(rel[0] + dx, rel[1] + dy, sigma, r, lam)
        fm = lc.field(rel[0] - dx, rel[1] - dy, sigma, r, lam)
        assert (fp[0] - fm[0]) / (2 * h) == pytest.approx(j[k], rel=1e-5, abs=1e-8)
        assert (fp[1] - fm[1]) / (2 * h) == pytest.approx(j[2 + k], rel=1e-5, abs=1e-8)
    for u in ((0.0, 0.0), (0.15, -0.1)):
        centre = (0.0, 0.0)
        fx, fy = lc.field(rel[0], rel[1], sigma, r, lam)
        ux, uy = fx + u[0], fy + u[1]
        pose = Pose2(rel[0], rel[1], math.atan2(uy, ux))
        v, w = lc.control(pose, centre, u, sigma, r, v_max, w_max=10.0)
        # the robot moves with the flow f while the centre moves with u: relative motion is f
        dt = 1e-5
        before = lc.heading(rel, centre, u, sigma, r, v_max)
        after = lc.heading((rel[0] + fx * dt, rel[1] + fy * dt), centre, u, sigma, r, v_max)
        assert w == pytest.approx(math.remainder(after - before, 2 * math.pi) / dt, rel=1e-3, abs=1e-6)
        assert v == pytest.approx(min(v_max, math.hypot(ux, uy)))


def test_role_rule_one_keeps_its_course_and_roles_swap() -> None:
    """Head-on, exactly one of the two avoids (the one farther from its destination); once it
    is avoiding, the other keeps its course; when only one is in the other's way, that one is
    the obstacle (roles swap with the obstruction)."""
    a = Mover(P1, (0.0, 0.0), (0.5, 0.0), (10.0, 0.0))
    b = Mover(P2, (2.0, 0.05), (-0.5, 0.0), (-1.0, 0.0))
    assert lc.must_avoid(a, b, 0.77) != lc.must_avoid(b, a, 0.77)
    assert lc.must_avoid(a, b, 0.77)  # a has 10 m to go, b 3 m
    a_avoiding = Mover(P1, (0.0, 0.0), (0.5, 0.0), (10.0, 0.0), avoiding=P2)
    assert not lc.must_avoid(b, a_avoiding, 0.77)
    # b stands still in a's way: a avoids b, b is obstructed by nothing
    b_still = Mover(P2, (2.0, 0.05), (0.0, 0.0), (2.0, 0.05))
    assert lc.must_avoid(a, b_still, 0.77) and not lc.must_avoid(b_still, a, 0.77)
    # a robot behind me going my way at my speed obstructs nothing
    follower = Mover(P2, (-1.0, 0.0), (0.5, 0.0), (10.0, 0.0))
    assert not lc.must_avoid(a, follower, 0.77) and not lc.must_avoid(follower, a, 0.77)


def test_give_way_spot_is_clear_of_the_keepers_way() -> None:
    """The waiting spot lies off the keeper's line and away from it."""
    import numpy as np

    xs, ys = np.meshgrid(np.arange(0.0, 6.0, 0.2), np.arange(0.0, 2.0, 0.2))
    keeper = Mover(P1, (0.5, 1.0), (0.5, 0.0), (6.0, 1.0))
    order = lc.give_way_spot(xs.ravel(), ys.ravel(), (2.5, 1.0), keeper, 0.64)
    assert order
    x, y = xs.ravel()[order[0]], ys.ravel()[order[0]]
    assert abs(y - 1.0) >= 0.64 and math.dist((x, y), (0.5, 1.0)) >= 0.84


ROOM = """2D-Map
LineMinPos: 0 0
LineMaxPos: {w} {h}
NumLines: {n}
{cairns}
LINES
{lines}
"""


def write_map(tmp: Path, w: float, h: float, homes: dict[RobotId, tuple[float, float, float]],
              walls: list[tuple[float, float, float, float]] = ()) -> Path:  # type: ignore[assignment]
    """An ARIA map: a w x h m room (plus inner walls), pursuer homes as RobotHome cairns."""
    segs = [(0, 0, w, 0), (w, 0, w, h), (w, h, 0, h), (0, h, 0, 0), *walls]
    lines = "\n".join(" ".join(str(round(1000 * v)) for v in s) for s in segs)
    cairns = "\n".join(
        f'Cairn: RobotHome {round(1000 * x)} {round(1000 * y)} {th} "" ICON "pursuer{r.number}"'
        for r, (x, y, th) in homes.items()
    )
    path = tmp / "room.map"
    text = ROOM.format(w=round(1000 * w), h=round(1000 * h), n=len(segs), cairns=cairns, lines=lines)
    path.write_text(text)
    return path


def drive(tmp: Path, w: float, h: float, homes: dict[RobotId, tuple[float, float, float]],
          goals: dict[RobotId, tuple[float, float]], walls: list[tuple[float, float, float, float]] = (),  # type: ignore[assignment]
          limit_s: float = 90.0) -> tuple[LockstepGame, dict[RobotId, float]]:
    """Lock-step game of the paper's navigation with the team's targets forced to ``goals``
    (the evader stays still, far away: beyond camera range); returns the game and each
    pursuer's arrival time."""
    cfg = load_config(None, sim={"seed": 3, "pursuers": len(homes)},
                      game={"map": str(write_map(tmp, w, h, homes, walls)), "evader_policy": "static",
                            "policy": "improved-global-max", "max_time_s": limit_s})
    game = LockstepGame(cfg)
    arrived: dict[RobotId, float] = {}
    decision = Decision("improved-global-max", False, dict(goals), dict.fromkeys(goals, "searcher"))
    while game.world.time_s < limit_s and len(arrived) < len(goals):
        for rid in goals:
            runner = game.runners[rid]  # the tick's own time, so the policy keeps the forced decision
            tick_s = round(game.world.time_s + 0.1, 9)
            runner.state = replace(runner.state, decision=decision, decided_s=tick_s)
        game.cycle()
        for rid, g in goals.items():
            p = game.world.robots[rid].pose
            if rid not in arrived and math.dist((p.x_m, p.y_m), g) < 0.3:
                arrived[rid] = game.world.time_s
    return game, arrived


@pytest.mark.slow  # a few seconds of lock-step: the fast tier stays under two minutes
def test_two_pursuers_head_on_in_the_open_pass_without_contact(tmp_path: Path) -> None:
    """Head-on on the same line: one goes round the other on a limit cycle; no contact."""
    homes = {P1: (2.0, 4.0, 0.0), P2: (12.0, 4.0, 180.0)}
    game, arrived = drive(tmp_path, 60.0, 8.0, homes, {P1: (12.0, 4.0), P2: (2.0, 4.0)})
    assert set(arrived) == {P1, P2}
    assert game.world.robot_robot_collisions == 0 and game.world.min_pursuer_separation_m > 0.6
    assert max(arrived.values()) < 40.0


@pytest.mark.slow  # a few seconds of lock-step: the fast tier stays under two minutes
def test_two_pursuers_crossing_pass_without_contact(tmp_path: Path) -> None:
    """Paths crossing at right angles, both arriving at the crossing together."""
    homes = {P1: (2.0, 6.0, 0.0), P2: (8.0, 0.8, 90.0)}
    game, arrived = drive(tmp_path, 60.0, 12.0, homes, {P1: (14.0, 6.0), P2: (8.0, 11.2)})
    assert set(arrived) == {P1, P2}
    assert game.world.robot_robot_collisions == 0 and game.world.min_pursuer_separation_m > 0.6


@pytest.mark.slow  # a few seconds of lock-step: the fast tier stays under two minutes
def test_two_pursuers_head_on_in_a_corridor_give_way(tmp_path: Path) -> None:
    """In a 2 m corridor there is no room for the cycle: one steps aside and waits."""
    walls = [(0.0, 3.0, 16.0, 3.0), (0.0, 5.0, 16.0, 5.0)]
    homes = {P1: (1.0, 4.0, 0.0), P2: (15.0, 4.0, 180.0)}
    game, arrived = drive(tmp_path, 60.0, 8.0, homes, {P1: (15.0, 4.0), P2: (1.0, 4.0)}, walls)
    assert set(arrived) == {P1, P2}
    assert game.world.robot_robot_collisions == 0 and game.world.min_pursuer_separation_m > 0.55
    assert sum(r.wall_collisions for r in game.world.robots.values()) == 0


@pytest.mark.slow  # a whole game: over 5 s
def test_three_pursuers_meeting_in_the_middle_pass_without_contact(tmp_path: Path) -> None:
    """Any number of pursuers: three converge on one point from three sides and cross it."""
    homes = {P1: (2.0, 6.0, 0.0), P2: (14.0, 6.0, 180.0), P3: (8.0, 0.8, 90.0)}
    goals = {P1: (14.0, 6.5), P2: (2.0, 5.5), P3: (8.0, 11.2)}
    game, arrived = drive(tmp_path, 60.0, 12.0, homes, goals)
    assert set(arrived) == {P1, P2, P3}
    assert game.world.robot_robot_collisions == 0 and game.world.min_pursuer_separation_m > 0.6


@pytest.mark.slow  # a few seconds of lock-step: the fast tier stays under two minutes
def test_pursuer_passes_a_parked_one_in_a_corridor(tmp_path: Path) -> None:
    """A pursuer parked in the middle of a 2.4 m corridor (its target is where it stands): the
    other gets past it to the far end, with no contact, no wall stall and no deadlock."""
    walls = [(0.0, 2.8, 16.0, 2.8), (0.0, 5.2, 16.0, 5.2)]
    homes = {P1: (1.0, 4.0, 0.0), P2: (8.0, 4.0, 90.0)}
    game, arrived = drive(tmp_path, 60.0, 8.0, homes, {P1: (15.0, 4.0), P2: (8.0, 4.0)}, walls)
    assert P1 in arrived and arrived[P1] < 60.0
    parked = game.world.robots[P2].pose
    assert math.dist((parked.x_m, parked.y_m), (8.0, 4.0)) < 0.3  # it kept its place
    assert game.world.robot_robot_collisions == 0 and game.world.min_pursuer_separation_m > 0.55
    assert sum(r.wall_collisions for r in game.world.robots.values()) == 0
