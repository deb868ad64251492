"""The view of one simulated robot that hardware emulators are built on.

The world (``sim_agent.world.simulator``) owns the physics; an emulator (P2OS, SICK LMS, camera)
serves one robot's wire protocol from this port: it forwards velocity commands and reads the
robot's latest simulated odometry, laser scan and ground-truth pose. Implementations must be
thread-safe, because emulators serve sockets from their own threads.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from agent.types import LaserScan, Odometry, Pose2


class SimRobotPort(Protocol):
    """One robot in the simulated world, as a hardware emulator sees it."""

    @property
    def name(self) -> str:
        """A short label such as ``pursuer/1``."""
        ...

    def command(self, v_mps: float, w_radps: float) -> None:
        """Set the wheel-level velocity target (the world applies accel limits)."""

    def latest_odometry(self) -> Odometry:
        """Odometry as the robot's encoders would integrate it (with odometric error)."""
        ...

    def latest_scan(self) -> LaserScan | None:
        """The most recent simulated laser scan, or None before the first one."""
        ...

    def truth(self) -> Pose2:
        """Ground-truth pose in the world frame (MobileSim's SIM_STAT)."""
        ...


@runtime_checkable
class TeleportPort(SimRobotPort, Protocol):
    """A robot the simulator can move by hand (MobileSim's SIM_SET_POSE)."""

    def teleport(self, pose: Pose2) -> None:
        """Put the robot at the true pose ``pose`` (world frame) at once; its odometry keeps
        counting from where it was, and its next laser scan is taken from the new pose."""
