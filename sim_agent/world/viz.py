"""What the simulated world shows in Rerun: true poses, headings, trajectories, laser scans,
the walking people (in their shirt colours) and collision counts (entity paths under
``world/truth``)."""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

from agent.types import RobotId, Role
from sim_agent.world.simulator import World

COLORS = {Role.PURSUER: (40, 110, 240), Role.EVADER: (235, 60, 40)}
TRAIL_EVERY_STEPS = 5
SCAN_EVERY_STEPS = 5


class WorldViz:
    """Called after every world step; logs at a few Hz so recordings stay small."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self.trails: dict[RobotId, list[tuple[float, float]]] = {}

    def __call__(self, world: World) -> None:
        rec = self.rec
        rec.set_time("tick", sequence=world.steps)
        rec.set_time("sim_time", duration=world.time_s)
        robots = sorted(world.robots.values(), key=lambda r: r.rid)
        rec.log(
            "world/truth/robots",
            rr.Points2D(
                [(r.pose.x_m, r.pose.y_m) for r in robots],
                radii=[r.radius_m for r in robots],
                colors=[COLORS[r.rid.role] for r in robots],
                labels=[str(r.rid) for r in robots],
            ),
        )
        rec.log(
            "world/truth/headings",
            rr.Arrows2D(
                origins=[(r.pose.x_m, r.pose.y_m) for r in robots],
                vectors=[
                    (0.4 * math.cos(r.pose.theta_rad), 0.4 * math.sin(r.pose.theta_rad)) for r in robots
                ],
                colors=[COLORS[r.rid.role] for r in robots],
            ),
        )
        if world.people:
            people = world.people
            rec.log(
                "world/truth/people",
                rr.Points2D(
                    [(q.x_m, q.y_m) for q in people],
                    radii=[q.radius_m for q in people],
                    colors=[q.shirt_bgr[::-1] for q in people],
                    labels=[f"person{q.pid}" for q in people],
                ),
            )
        if world.steps % TRAIL_EVERY_STEPS == 0:
            for r in robots:
                trail = self.trails.setdefault(r.rid, [])
                trail.append((r.pose.x_m, r.pose.y_m))
                rec.log(
                    f"world/truth/trails/{r.rid.role.value}{r.rid.number}",
                    rr.LineStrips2D([trail], radii=0.02, colors=[COLORS[r.rid.role]]),
                )
            rec.log("health/robot_robot_collisions", rr.Scalars(world.robot_robot_collisions))
            rec.log("health/wall_collisions", rr.Scalars(sum(r.wall_collisions for r in robots)))
            if world.people:
                rec.log("health/robot_person_contacts", rr.Scalars(len(world.crowd.blamed)))
        if world.steps % SCAN_EVERY_STEPS == 0:
            for r in robots:
                scan = world.scan_cache.get(r.rid)
                if scan is None:
                    continue
                b = r.pose.theta_rad + scan.bearings_rad
                ok = scan.ranges_m < scan.max_range_m
                pts = np.stack(
                    [r.pose.x_m + scan.ranges_m * np.cos(b), r.pose.y_m + scan.ranges_m * np.sin(b)], 1
                )
                rec.log(
                    f"world/truth/scans/{r.rid.role.value}{r.rid.number}",
                    rr.Points2D(pts[ok], radii=0.025, colors=[COLORS[r.rid.role]]),
                )
