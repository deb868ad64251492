"""Driver interfaces: the only things the runner knows about hardware.

A driver translates between wire bytes and SI values and fails safe. Real drivers run a
reader thread that fills a bounded queue; :meth:`poll` drains it without blocking, so the
runner's tick never waits on a device. Simulated drivers (``sim_agent``) implement the same
protocols against the simulated world.

Contract for every driver:
  * ``poll()`` never blocks and never raises for an operational problem; a lost link is
    reported through :attr:`fault` (None when healthy) and recovered by the driver itself.
  * ``close()`` is idempotent and leaves the device safe (base: zero velocity, motors off).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from agent.types import DetectionSet, LaserScan, Odometry


class DriverError(RuntimeError):
    """A driver could not do what was asked; the message says what and how to fix it."""


class DeviceNotFound(DriverError):
    """The configured port or device does not exist."""


class PermissionDeniedOnPort(DriverError):
    """The port exists but this user may not open it (usually: not in the dialout group)."""


class ProtocolError(DriverError):
    """The device answered with something the protocol does not allow."""


@runtime_checkable
class BaseDriver(Protocol):
    """A differential-drive base: velocity in, odometry out."""

    @property
    def fault(self) -> str | None: ...

    def command_velocity(self, v_mps: float, w_radps: float) -> None:
        """Ask for a forward speed (m/s) and turn rate (rad/s, CCW positive)."""

    def stop(self) -> None:
        """Command zero velocity at once."""

    def poll(self) -> list[Odometry]:
        """Odometry readings received since the last poll, oldest first."""
        ...

    def close(self) -> None:
        """Stop, disable the motors, release the port."""


@runtime_checkable
class LaserDriver(Protocol):
    """A planar range finder."""

    @property
    def fault(self) -> str | None: ...

    def poll(self) -> list[LaserScan]:
        """Scans received since the last poll, oldest first."""
        ...

    def close(self) -> None:
        """Stop streaming and release the port."""


@runtime_checkable
class CameraDriver(Protocol):
    """A (pan-tilt-zoom) camera that reports evader detections per frame."""

    @property
    def fault(self) -> str | None: ...

    def point(self, pan_rad: float, tilt_rad: float, zoom: float) -> None:
        """Aim the camera: pan CCW-positive from the robot's heading, zoom in [0, 1]."""

    def poll(self) -> list[DetectionSet]:
        """One detection set per processed frame since the last poll (empty sets included)."""
        ...

    def close(self) -> None:
        """Release the camera and its control line."""
