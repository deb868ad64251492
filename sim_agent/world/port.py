"""A thread-safe :class:`~sim_agent.emulators.robot_port.SimRobotPort` onto one robot of a world.

Hardware emulators (P2OS, SICK LMS) serve sockets from their own threads while the world
process steps the physics; every call here takes the world's lock, so an emulator never sees
a half-stepped world.
"""

from __future__ import annotations

import threading

from agent.types import LaserScan, Odometry, Pose2, RobotId
from sim_agent.world.simulator import World


class WorldRobotPort:
    """One robot of ``world`` as its emulators see it."""

    def __init__(self, world: World, rid: RobotId, lock: threading.Lock) -> None:
        self._world, self._rid, self._lock = world, rid, lock

    @property
    def name(self) -> str:
        return str(self._rid)

    def command(self, v_mps: float, w_radps: float) -> None:
        with self._lock:
            self._world.command(self._rid, v_mps, w_radps)

    def latest_odometry(self) -> Odometry:
        with self._lock:
            return self._world.odometry(self._rid)

    def latest_scan(self) -> LaserScan | None:
        with self._lock:
            return self._world.scan_cache.get(self._rid)

    def truth(self) -> Pose2:
        with self._lock:
            return self._world.robots[self._rid].pose
