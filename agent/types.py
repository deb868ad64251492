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
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy is imported where arrays are made: the CLI starts without it
    import numpy as np
    from numpy.typing import NDArray

Point = tuple[float, float]  # a position in metres (x, y), in the frame of its context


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
    OBJECT = "object"  # a moving body this robot's laser tracks (number: track id); never on the bus


class Phase(StrEnum):
    """What a robot is doing (shared in its RobotState)."""

    SEARCH = "search"  # pursuer: the evader is not tracked
    PURSUE = "pursue"  # pursuer: tracking the evader
    FLEE = "flee"  # evader: a pursuer is near (or the smart evader always)
    HIDE = "hide"  # evader: heading for a hiding place
    WANDER = "wander"  # random evader
    IDLE = "idle"  # static evader
    STOPPED = "stopped"  # the game is over


class LogLevel(StrEnum):
    """Severity of a line the core asks the runner to log."""

    INFO = "INFO"
    WARN = "WARN"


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
        import numpy as np

        n = len(self.ranges_m)
        return self.angle_min_rad + self.angle_increment_rad * np.arange(n, dtype=np.float64)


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
    evader: int = 0  # which evader's marker (colour) this is: the number of evader/<n>


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One camera image with the pan, tilt and zoom the head had when it was taken.

    ``image`` is H x W x 3 BGR (OpenCV's order), read-only; ``optics`` the camera's
    intrinsics and mount; ``zoom`` in [0, 1] (wide to tele).
    Drivers yield frames; detection is a perception stage of the agent, which pairs each frame
    with the laser scan of the same tick.
    """

    stamp_s: float
    image: NDArray[np.uint8]
    optics: CameraModel
    pan_rad: float
    tilt_rad: float = 0.0
    zoom: float = 0.0


@dataclass(frozen=True, slots=True)
class DetectionSet:
    """All evader candidates from one camera frame (possibly none: a negative observation)."""

    stamp_s: float
    detections: tuple[Detection, ...]
    camera_pan_rad: float = 0.0
    fov_rad: float = math.radians(60.0)
    max_range_m: float = 8.0


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Intrinsics and mounting of a pan-tilt-zoom camera.

    ``hfov_wide_rad`` is the horizontal field of view at zoom 0; the focal length grows
    linearly with zoom up to ``zoom_ratio`` times at zoom 1. ``mount`` is the pan axis on the
    robot (``theta_rad``: where pan 0 looks); ``height_m`` the optical centre above the floor.
    """

    width_px: int = 320
    height_px: int = 240
    hfov_wide_rad: float = math.radians(48.8)
    zoom_ratio: float = 12.0
    mount: Pose2 = field(default_factory=lambda: Pose2(0.0, 0.0, 0.0))
    height_m: float = 0.45

    @property
    def cx_px(self) -> float:
        return (self.width_px - 1) / 2.0

    @property
    def cy_px(self) -> float:
        return (self.height_px - 1) / 2.0

    def focal_px(self, zoom: float = 0.0) -> float:
        """Focal length in pixels at ``zoom`` in [0, 1]."""
        z = min(max(zoom, 0.0), 1.0)
        wide = (self.width_px / 2.0) / math.tan(self.hfov_wide_rad / 2.0)
        return wide * (1.0 + (self.zoom_ratio - 1.0) * z)

    def hfov_rad(self, zoom: float = 0.0) -> float:
        """Horizontal field of view at ``zoom``."""
        return 2.0 * math.atan((self.width_px / 2.0) / self.focal_px(zoom))

    def column_bearing(self, u_px: float, pan_rad: float, zoom: float = 0.0) -> float:
        """Bearing (rad, robot frame, from the camera) of image column ``u_px``."""
        return wrap_angle(
            self.mount.theta_rad + pan_rad - math.atan((u_px - self.cx_px) / self.focal_px(zoom))
        )
