"""A simulated PTZ camera: renders the world, runs the real marker detector on the image.

The simulation hands the camera a callback that returns a :class:`WorldView` (the map, this
robot's true pose, the other robots — the evader with its :class:`MarkerPanel` — distractors,
the latest laser scan and the simulation time). Each :meth:`SimCamera.poll` renders at most
one frame per ``frame_period_s`` of simulation time from the camera pose (robot pose, mount,
pan), detects markers exactly as on the real robot, and returns the detection sets. Pan and
zoom follow :meth:`point` at a finite slew rate, like the real pedestal.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from agent.drivers.ptz_camera import (
    AimConfig,
    PtzPose,
    aim_pan,
    best_detection_bearing,
    slew_toward,
)
from agent.estimation.marker_detection import CameraModel, MarkerConfig, MarkerDetector
from agent.maps.grid import OccupancyGrid
from agent.types import DetectionSet, LaserScan, Pose2
from sim_agent.world.camera_render import Distractor, RenderedRobot, render_frame

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class WorldView:
    """The world as one robot's camera needs it at ``stamp_s`` (simulation seconds).

    ``pose`` is this robot's ground-truth pose; ``others`` every other robot (give the evader a
    marker); ``scan`` this robot's latest laser scan (None: detections carry no range).
    """

    stamp_s: float
    grid: OccupancyGrid
    pose: Pose2
    others: Sequence[RenderedRobot] = ()
    distractors: Sequence[Distractor] = ()
    scan: LaserScan | None = None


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
    max_range_m: float = 8.0
    noise: bool = True
    aim: AimConfig = field(default_factory=AimConfig)


class SimCamera:
    """:class:`~agent.ports.CameraDriver` for the simulator (see the module docstring)."""

    def __init__(
        self,
        world: Callable[[], WorldView],
        config: SimCameraConfig | None = None,
        detection: MarkerConfig | None = None,
        seed: int | None = 0,
    ) -> None:
        self.config = config or SimCameraConfig()
        self.detector = MarkerDetector(self.config.camera, detection or MarkerConfig())
        self._world = world
        self._rng = np.random.default_rng(seed) if self.config.noise else None
        self._pose = PtzPose()
        self._target = PtzPose()
        self._last_frame_s: float | None = None
        self._auto = False
        self._last_seen: tuple[float, float] | None = None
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
        """Aim by hand (leaves tracking mode); clamped to the pedestal's limits."""
        self._auto = False
        self._set_target(PtzPose(pan_rad, tilt_rad, zoom))

    def track(self, enabled: bool = True) -> None:
        """Let the camera follow the evader on its own and sweep while it is not seen."""
        self._auto = enabled

    def _set_target(self, pose: PtzPose) -> None:
        c = self.config
        self._target = PtzPose(
            min(max(pose.pan_rad, -c.pan_limit_rad), c.pan_limit_rad),
            min(max(pose.tilt_rad, c.tilt_limits_rad[0]), c.tilt_limits_rad[1]),
            min(max(pose.zoom, 0.0), 1.0),
        )

    def poll(self) -> list[DetectionSet]:
        """At most one detection set: rendered when a frame period of sim time has passed."""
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
        dset = self._frame(view)
        if self._auto:
            bearing = best_detection_bearing(dset, self.config.aim.min_confidence)
            if bearing is not None:
                self._last_seen = (view.stamp_s, bearing)
            pan = aim_pan(view.stamp_s, self._pose.pan_rad, self._last_seen, self.config.aim)
            self._set_target(PtzPose(pan, self._target.tilt_rad, self._target.zoom))
        return [dset]

    def _advance(self, dt: float) -> None:
        c, p, t = self.config, self._pose, self._target
        self._pose = PtzPose(
            slew_toward(p.pan_rad, t.pan_rad, c.pan_rate_radps, dt),
            slew_toward(p.tilt_rad, t.tilt_rad, c.tilt_rate_radps, dt),
            slew_toward(p.zoom, t.zoom, c.zoom_rate_per_s, dt),
        )

    def _frame(self, view: WorldView) -> DetectionSet:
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
        return self.detector.detect(
            frame.image,
            p.pan_rad,
            p.zoom,
            scan=view.scan,
            stamp_s=view.stamp_s,
            max_range_m=self.config.max_range_m,
            tilt_rad=p.tilt_rad,
        )

    def close(self) -> None:
        """Nothing to release; further polls return nothing."""
        self._closed = True
