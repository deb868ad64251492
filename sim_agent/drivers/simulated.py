"""Simulated drivers behind the real driver interfaces.

A :class:`RobotIO` holds one robot's pending sensor readings (bounded queues) and where its
commands go; the world (in lock-step) or the Zenoh link to the world process (multi-process
simulation) fills it. :class:`SimBase`, :class:`SimLaser` and :class:`SimCamera` are thin
views implementing ``BaseDriver``, ``LaserDriver`` and ``CameraDriver``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from agent.types import CameraFrame, DetectionSet, LaserScan, Odometry

QUEUE_LEN = 32


@dataclass(slots=True)
class RobotIO:
    """Pending readings for one simulated robot, and the sinks for its commands."""

    send_velocity: Callable[[float, float], None]
    send_pan: Callable[[float], None]
    odometry: deque[Odometry] = field(default_factory=lambda: deque(maxlen=QUEUE_LEN))
    scans: deque[LaserScan] = field(default_factory=lambda: deque(maxlen=QUEUE_LEN))
    camera: deque[CameraFrame | DetectionSet] = field(default_factory=lambda: deque(maxlen=QUEUE_LEN))
    fault: str | None = None


def _drain(q: deque) -> list:  # type: ignore[type-arg]
    out = []
    while q:
        out.append(q.popleft())
    return out


class SimBase:
    """``BaseDriver`` on a simulated robot."""

    def __init__(self, io: RobotIO) -> None:
        self.io = io
        self._closed = False

    @property
    def fault(self) -> str | None:
        return "closed" if self._closed else self.io.fault

    def command_velocity(self, v_mps: float, w_radps: float) -> None:
        """As the real driver: a non-finite command is a stop; none after close."""
        if self._closed:
            return
        if not (math.isfinite(v_mps) and math.isfinite(w_radps)):
            v_mps, w_radps = 0.0, 0.0
        self.io.send_velocity(v_mps, w_radps)

    def stop(self) -> None:
        if not self._closed:
            self.io.send_velocity(0.0, 0.0)

    def poll(self) -> list[Odometry]:
        return _drain(self.io.odometry)

    def close(self) -> None:
        self.stop()
        self._closed = True


class SimLaser:
    """``LaserDriver`` on a simulated robot."""

    def __init__(self, io: RobotIO) -> None:
        self.io = io
        self._closed = False

    @property
    def fault(self) -> str | None:
        return "closed" if self._closed else None

    def poll(self) -> list[LaserScan]:
        """New scans; none after close (the stream stops, as the real driver's does)."""
        scans = _drain(self.io.scans)
        return [] if self._closed else scans

    def close(self) -> None:
        self._closed = True


class SimCamera:
    """``CameraDriver`` on a simulated robot: rendered frames, or the world's detector model's
    detection sets."""

    def __init__(self, io: RobotIO) -> None:
        self.io = io

    @property
    def fault(self) -> str | None:
        return None

    def point(self, pan_rad: float, tilt_rad: float, zoom: float) -> None:
        self.io.send_pan(pan_rad)

    def poll(self) -> list[CameraFrame | DetectionSet]:
        return _drain(self.io.camera)

    def close(self) -> None:
        return None
