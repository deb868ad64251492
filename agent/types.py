"""Typed values that cross the boundary between drivers, the bus and the agent core.

All quantities are SI (m, rad, s); angles are CCW-positive. Poses are in the frame named by
the producer: odometry in the robot's odometric frame, everything shared in the team frame.
Arrays inside frozen dataclasses are made read-only by their constructors' callers
(see :func:`readonly`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum, StrEnum

import numpy as np
from numpy.typing import NDArray


def readonly(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``a`` with its writeable flag cleared (frozen dataclasses do not freeze arrays)."""
    a.flags.writeable = False
    return a


def wrap_angle(a: float) -> float:
    """Wrap an angle in radians to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Role(StrEnum):
    """What a robot plays in the game."""

    PURSUER = "pursuer"
    EVADER = "evader"
    WORLD = "world"  # the simulator's referee (announces time-outs); never a robot


@dataclass(frozen=True, slots=True, order=True)
class RobotId:
    """A robot's identity on the team: role plus a small integer id."""

    role: Role
    number: int

    def __str__(self) -> str:
        return f"{self.role.value}/{self.number}"

    @staticmethod
    def parse(text: str) -> RobotId:
        """Parse ``"pursuer/1"``; raises ValueError on anything else."""
        role, _, num = text.partition("/")
        return RobotId(Role(role), int(num))


@dataclass(frozen=True, slots=True)
class Pose2:
    """A planar pose: position in metres, heading in radians (CCW from +x)."""

    x_m: float
    y_m: float
    theta_rad: float

    def distance_to(self, other: Pose2) -> float:
        return math.hypot(other.x_m - self.x_m, other.y_m - self.y_m)

    def compose(self, local: Pose2) -> Pose2:
        """This pose followed by ``local`` expressed in this pose's frame."""
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        return Pose2(
            self.x_m + c * local.x_m - s * local.y_m,
            self.y_m + s * local.x_m + c * local.y_m,
            wrap_angle(self.theta_rad + local.theta_rad),
        )

    def inverse(self) -> Pose2:
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        return Pose2(-c * self.x_m - s * self.y_m, s * self.x_m - c * self.y_m, -self.theta_rad)


@dataclass(frozen=True, slots=True)
class Odometry:
    """One odometry reading from a base driver.

    ``pose`` is in the odometric frame (starts at the origin when the driver starts).
    ``truth`` is the ground-truth pose in the team frame, only simulators fill it.
    """

    stamp_s: float
    pose: Pose2
    v_mps: float
    w_radps: float
    stalled: bool = False
    battery_v: float | None = None
    truth: Pose2 | None = None


class BeamFlag(int, Enum):
    """Per-beam laser status."""

    OK = 0
    NO_RETURN = 1
    DAZZLE = 2
    ROBOT = 3  # set by the agent: the return is (probably) another robot, not the building


@dataclass(frozen=True, slots=True)
class LaserScan:
    """A planar range scan in the sensor frame; beam i points at angle_min + i*increment.

    ``mount`` is the sensor pose on the robot. ``flags`` holds one :class:`BeamFlag` per beam;
    beams with NO_RETURN carry ``max_range_m``.
    """

    stamp_s: float
    angle_min_rad: float
    angle_increment_rad: float
    ranges_m: NDArray[np.float64]
    max_range_m: float
    flags: NDArray[np.uint8] | None = None
    mount: Pose2 = field(default_factory=lambda: Pose2(0.0, 0.0, 0.0))

    @property
    def bearings_rad(self) -> NDArray[np.float64]:
        return self.angle_min_rad + self.angle_increment_rad * np.arange(len(self.ranges_m))


@dataclass(frozen=True, slots=True)
class Detection:
    """One evader candidate seen by the camera, in the robot frame.

    ``range_m`` is None when no range could be measured (the laser supplies it later).
    ``confidence`` is in [0, 1].
    """

    bearing_rad: float
    range_m: float | None
    confidence: float = 1.0
    sigma_bearing_rad: float = math.radians(1.0)
    sigma_range_m: float = 0.05


@dataclass(frozen=True, slots=True)
class DetectionSet:
    """All evader candidates from one camera frame (possibly none: a negative observation)."""

    stamp_s: float
    detections: tuple[Detection, ...]
    camera_pan_rad: float = 0.0
    fov_rad: float = math.radians(60.0)
    max_range_m: float = 8.0
