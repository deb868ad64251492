"""The interfaces the runner is written against: drivers, the team bus, the visualizer, the clock.

Each run mode (robot, multi-process simulation, lock-step; see :mod:`agent.wiring`) plugs in
its own implementations: the runner knows nothing else of hardware, Zenoh, Rerun or time.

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

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from agent.errors import DeviceNotFound, DriverError, PermissionDeniedOnPort, ProtocolError
from agent.protocol.messages import Message
from agent.types import CameraFrame, DetectionSet, LaserScan, Odometry, RobotId
from agent.viz.events import VizItem

__all__ = [
    "BaseDriver", "Bus", "CameraDriver", "Clock", "DeviceNotFound", "DriverError", "Inbox", "LaserDriver",
    "PermissionDeniedOnPort", "ProtocolError", "Visualizer",
]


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

    def poll(self) -> list[CameraFrame | DetectionSet]:
        """What the camera produced since the last poll, oldest first: frames for the agent's
        perception stage, or detection sets from a camera or simulator that detects itself
        (empty sets included)."""
        ...

    def close(self) -> None:
        """Release the camera and its control line."""


@dataclass(slots=True)
class Inbox:
    """What a bus delivered since the last drain."""

    messages: list[Message] = field(default_factory=list)
    lost: list[RobotId] = field(default_factory=list)


class Bus(Protocol):
    """Team communication as the runner sees it (Zenoh on robots, in-memory in lock-step)."""

    def publish(self, msg: Message) -> None: ...

    def drain(self) -> Inbox: ...

    def close(self) -> None: ...


class Visualizer(Protocol):
    """Where visual items go; must never block or raise into the loop."""

    def log(self, tick: int, now: float, items: tuple[VizItem, ...]) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class Clock(Protocol):
    """An agent's time base, in seconds: the ``now`` of its ticks and the stamps of its readings.

    One clock per agent: the runner and every driver that stamps readings read the same one
    (:mod:`agent.wiring` builds them from it), since the core compares those stamps with ``now``
    and SLAM pairs each scan with the odometry at its stamp. Robots run on the host's monotonic
    clock (:class:`agent.clock.MonotonicClock`), simulations on the world's.
    """

    def now(self) -> float:
        """The current time (s); never goes back."""
        ...
