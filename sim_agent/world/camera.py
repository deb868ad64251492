"""A simulated PTZ camera: renders the world from the camera's pose, as the real one films it.

The simulation hands the camera a callback that returns a :class:`WorldView` (the map, this
robot's true pose, the other robots — the evader with its :class:`MarkerPanel` — distractors
and the simulation time). Each :meth:`SimCamera.poll` renders at most one frame per
``frame_period_s`` of simulation time from the camera pose (robot pose, mount, pan) and
returns it as a :class:`~agent.types.CameraFrame`; the agent's perception stage detects the
marker in it with its own laser scan, exactly as on the robot. Pan and zoom follow
:meth:`point` at a finite slew rate, like the real pedestal.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from agent.drivers.ptz_units import PtzPose, slew_toward
from agent.maps.grid import OccupancyGrid
from agent.types import CameraFrame, CameraModel, Pose2
from sim_agent.world.camera_render import Distractor, RenderedRobot, render_frame

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class WorldView:
    """The world as one robot's camera needs it at ``stamp_s`` (simulation seconds).

    ``pose`` is this robot's ground-truth pose; ``others`` every other robot (give the evader a
    marker).
    """

    stamp_s: float
    grid: OccupancyGrid
    pose: Pose2
    others: Sequence[RenderedRobot] = ()
    distractors: Sequence[Distractor] = ()


@dataclass(frozen=True, slots=True)
class SimCameraConfig:
    """Camera geometry, frame rate (sim time), pedestal slew rates (rad/s) and pan limits."""

    camera: CameraModel = field(default_factory=CameraModel)
    frame_period_s: float = 0.2
    pan_rate_radps: float = math.radians(80.0)
    tilt_rate_radps: float = math.radians(50.0)
    zoom_rate_per_s: float = 0.5
    pan_limit_rad: float = math.radians(100.0)
    tilt_limits_rad: tuple[float, float] = (math.radians(-25.0), math.radians(25.0))
    noise: bool = True


class SimCamera:
    """A rendering PTZ camera for the simulator (see the module docstring)."""

    def __init__(self, world: Callable[[], WorldView], config: SimCameraConfig | None = None,
                 seed: int | None = 0) -> None:
        self.config = config or SimCameraConfig()
        self._world = world
        self._rng = np.random.default_rng(seed) if self.config.noise else None
        self._pose = PtzPose()
        self._target = PtzPose()
        self._last_frame_s: float | None = None
        self._fault: str | None = None
        self._closed = False

    @property
    def fault(self) -> str | None:
        return self._fault

    @property
    def pose(self) -> PtzPose:
        """Where the simulated pedestal points now."""
        return self._pose

    def point(self, pan_rad: float, tilt_rad: float, zoom: float) -> None:
        """Aim; clamped to the pedestal's limits, reached at its slew rates."""
        c = self.config
        self._target = PtzPose(
            min(max(pan_rad, -c.pan_limit_rad), c.pan_limit_rad),
            min(max(tilt_rad, c.tilt_limits_rad[0]), c.tilt_limits_rad[1]),
            min(max(zoom, 0.0), 1.0),
        )

    def poll(self) -> list[CameraFrame]:
        """At most one frame: rendered when a frame period of sim time has passed."""
        if self._closed:
            return []
        try:
            view = self._world()
        except Exception as e:  # the driver contract: poll reports faults, never raises
            self._fault = f"world view unavailable: {e}"
            log.warning("%s", self._fault)
            return []
        self._fault = None
        last = self._last_frame_s
        if last is not None and view.stamp_s - last < self.config.frame_period_s:
            return []
        dt = 0.0 if last is None else view.stamp_s - last
        self._last_frame_s = view.stamp_s
        self._advance(dt)
        return [self._frame(view)]

    def _advance(self, dt: float) -> None:
        c, p, t = self.config, self._pose, self._target
        self._pose = PtzPose(
            slew_toward(p.pan_rad, t.pan_rad, c.pan_rate_radps, dt),
            slew_toward(p.tilt_rad, t.tilt_rad, c.tilt_rate_radps, dt),
            slew_toward(p.zoom, t.zoom, c.zoom_rate_per_s, dt),
        )

    def _frame(self, view: WorldView) -> CameraFrame:
        cam = self.config.camera
        p = self._pose
        mount = cam.mount
        camera_pose = view.pose.compose(Pose2(mount.x_m, mount.y_m, mount.theta_rad + p.pan_rad))
        frame = render_frame(
            view.grid,
            camera_pose,
            cam.hfov_rad(p.zoom),
            cam.width_px,
            cam.height_px,
            view.others,
            view.distractors,
            self._rng,
            camera_height_m=cam.height_m,
            tilt_rad=p.tilt_rad,
        )
        image = frame.image
        image.flags.writeable = False
        return CameraFrame(view.stamp_s, image, cam, p.pan_rad, p.tilt_rad, p.zoom)

    def close(self) -> None:
        """Nothing to release; further polls return nothing."""
        self._closed = True
