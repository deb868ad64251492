"""Kinematics, limits, collisions and odometry of the simulated world."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.config import RobotConfig, SimConfig
from agent.types import Pose2, RobotId, Role
from sim_agent.world.simulator import DT_S, World, integrate_unicycle
from tests.worlds import box_room

P1, P2, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)


def world_with(robots: list[tuple[RobotId, Pose2]], sim: SimConfig | None = None) -> World:
    return World(
        box_room(), robots, sim or SimConfig(odometry_error=0.0), RobotConfig(), np.random.default_rng(0)
    )


def test_unicycle_straight_and_arc() -> None:
    """Eq. (2) integrated exactly: straight line, and a quarter circle of radius v/w."""
    p = integrate_unicycle(Pose2(1.0, 2.0, 0.0), 0.5, 0.0, 2.0)
    assert (p.x_m, p.y_m, p.theta_rad) == pytest.approx((2.0, 2.0, 0.0))
    r, w = 1.0, 0.5
    q = integrate_unicycle(Pose2(0.0, 0.0, 0.0), r * w, w, (math.pi / 2) / w)
    assert (q.x_m, q.y_m, q.theta_rad) == pytest.approx((1.0, 1.0, math.pi / 2), abs=1e-9)


def test_speed_turn_rate_and_acceleration_limits() -> None:
    """Commands beyond the Pioneer limits are clamped; speed ramps at 0.3 m/s² up, 0.6 down."""
    w = world_with([(P1, Pose2(1.0, 3.0, 0.0))])
    w.command(P1, 5.0, 10.0)
    w.step()
    assert w.robots[P1].v_mps == pytest.approx(0.3 * DT_S)
    for _ in range(40):
        w.command(P1, 5.0, 10.0)
        w.step()
    assert w.robots[P1].v_mps == pytest.approx(0.75)
    assert abs(w.robots[P1].w_radps) <= math.radians(100.0) + 1e-9
    w.command(P1, 0.0, 0.0)
    w.step()
    assert w.robots[P1].v_mps == pytest.approx(0.75 - 0.6 * DT_S)


def test_watchdog_stops_a_silent_robot() -> None:
    """A robot whose commands stop coming halts after the 2 s firmware watchdog."""
    w = world_with([(P1, Pose2(1.0, 3.0, 0.0))])
    w.command(P1, 0.3, 0.0)
    for _ in range(15):
        w.step()
    assert w.robots[P1].v_mps > 0.25
    for _ in range(20):
        w.step()
    assert w.robots[P1].v_mps == 0.0


def test_wall_collision_stalls_and_counts_once() -> None:
    """Driving into a wall stops the robot at the wall, flags a stall, counts one collision."""
    w = world_with([(P1, Pose2(9.0, 3.0, 0.0))])
    for _ in range(60):
        w.command(P1, 0.5, 0.0)
        w.step()
    r = w.robots[P1]
    assert r.stalled and r.v_mps == 0.0
    assert r.wall_collisions == 1
    assert r.pose.x_m < 10.0 - r.radius_m
    assert w.odometry(P1).stalled


def test_robot_robot_collision_counted_once_per_contact() -> None:
    """Two robots driving head on stop in contact; the pair counts one collision."""
    w = world_with([(P1, Pose2(3.0, 3.0, 0.0)), (P2, Pose2(5.0, 3.0, math.pi))])
    for _ in range(60):
        w.command(P1, 0.4, 0.0)
        w.command(P2, 0.4, 0.0)
        w.step()
    assert w.robot_robot_collisions == 1
    assert w.robots[P1].pose.distance_to(w.robots[P2].pose) >= 2 * 0.26 - 1e-6
    assert w.min_pursuer_separation_m == pytest.approx(
        w.robots[P1].pose.distance_to(w.robots[P2].pose), abs=0.05
    )


def test_odometry_error_is_multiplicative_and_seeded() -> None:
    """Odometry drifts by about the configured fraction of the distance, the same for a seed."""

    def run(seed: int) -> tuple[float, float]:
        w = World(
            box_room(20.0, 6.0),
            [(P1, Pose2(1.0, 3.0, 0.0))],
            SimConfig(odometry_error=0.0075),
            RobotConfig(),
            np.random.default_rng(seed),
        )
        for _ in range(200):
            w.command(P1, 0.5, 0.0)
            w.step()
        o = w.odometry(P1)
        return o.pose.x_m, o.truth.x_m - 1.0 if o.truth else 0.0

    (odo, true), again = run(1), run(1)
    assert (odo, true) == again
    assert odo != true
    assert abs(odo - true) / true < 0.01


def test_start_inside_a_wall_is_rejected() -> None:
    """A robot placed in an obstacle is a configuration error, not a silent stall."""
    with pytest.raises(ValueError, match="inside an obstacle"):
        world_with([(P1, Pose2(0.05, 3.0, 0.0))])
