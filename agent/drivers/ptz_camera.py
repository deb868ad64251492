"""PTZ camera driver: frames with the head's pose, and pan/tilt/zoom control, for a real robot.

:class:`PtzCameraDriver` is the :class:`~agent.ports.CameraDriver` of a Sony EVI-D30/D70 (VISCA)
or Canon VC-C4 camera. A worker thread grabs frames (:mod:`agent.drivers.frames`), services the
control line and stamps each frame with the injected clock and the pan/tilt/zoom the head had
when it was taken; :meth:`~PtzCameraDriver.poll` returns them as
:class:`~agent.types.CameraFrame`. The driver does no perception and no aiming of its own: the
agent's perception stage detects the marker (with its laser scan), and the agent core decides
where to look; :meth:`~PtzCameraDriver.point` only executes that.

:class:`PtzController` paces commands (cameras are slow: one every 0.3 s) and tracks the pose
the camera reports, or predicts it from slew rates when the line is unidirectional. The
model-specific part is a :class:`~agent.drivers.ptz_units.PtzUnit` (over the codecs in
:mod:`agent.wire.visca` and :mod:`agent.wire.vcc4`), the line a
:class:`~agent.drivers.ptz_lines.ControlLine`; a new model is a codec, a unit and a
:class:`PtzModelName`.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum

from agent.drivers.frames import Frames, FrameSource
from agent.drivers.ptz_lines import AuxControlLine, ControlLine, SerialControlLine
from agent.drivers.ptz_units import Outgoing, PtzPose, PtzUnit, Vcc4Ptz, ViscaPtz, slew_toward
from agent.ports import DriverError
from agent.types import CameraFrame, CameraModel, DetectionSet
from agent.wire.visca import EVI_D30, EVI_D70

log = logging.getLogger(__name__)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


# --------------------------------------------------------------------------------------------
# Controller: pacing, pose tracking
# --------------------------------------------------------------------------------------------


class PtzController:
    """Sends a PTZ unit's messages over a line at the camera's pace and tracks its pose.

    A "busy" answer (VC-C4 ``31``, VISCA buffer full) re-sends the last message, at most
    ``max_retries`` times.

    Not thread-safe by itself: one thread calls :meth:`service`; :meth:`set_target` may be
    called from another (it only swaps an immutable value).
    """

    def __init__(
        self,
        line: ControlLine,
        unit: PtzUnit,
        command_interval_s: float = 0.3,
        inquiry_interval_s: float = 1.0,
        min_step_rad: float = math.radians(0.5),
        max_retries: int = 5,
    ) -> None:
        self.line = line
        self.unit = unit
        self.command_interval_s = command_interval_s
        self.inquiry_interval_s = inquiry_interval_s
        self.min_step_rad = min_step_rad
        self._queue: collections.deque[Outgoing] = collections.deque(unit.startup())
        self._target = PtzPose()
        self._sent = PtzPose()  # the start-up sequence centres the camera and zooms out
        self._estimate = PtzPose()
        self._last_send_s = -math.inf
        self._last_inquiry_s = -math.inf
        self._last_service_s: float | None = None
        self.bidirectional = False
        self.last_error: str | None = None
        self.max_retries = max_retries
        self._last_msg: Outgoing | None = None
        self._retries = 0

    def set_target(self, pose: PtzPose) -> None:
        """Where the camera should point; clamped to the unit's limits."""
        plo, phi = self.unit.pan_limits_rad
        tlo, thi = self.unit.tilt_limits_rad
        self._target = PtzPose(
            _clamp(pose.pan_rad, plo, phi),
            _clamp(pose.tilt_rad, tlo, thi),
            _clamp(pose.zoom, 0.0, 1.0),
        )

    @property
    def target(self) -> PtzPose:
        return self._target

    @property
    def pose(self) -> PtzPose:
        """Best current estimate: last reported pose, advanced toward the sent target."""
        return self._estimate

    def _moves(self, target: PtzPose) -> tuple[list[Outgoing], PtzPose]:
        """Messages for what changed since the last sent pose, and the pose sent after them."""
        sent = self._sent
        out: list[Outgoing] = []
        pan, tilt, zoom = sent.pan_rad, sent.tilt_rad, sent.zoom
        if (
            abs(target.pan_rad - pan) >= self.min_step_rad
            or abs(target.tilt_rad - tilt) >= self.min_step_rad
        ):
            out += self.unit.pan_tilt(target)
            pan, tilt = target.pan_rad, target.tilt_rad
        if abs(target.zoom - zoom) >= 0.01:
            out += self.unit.zoom(target.zoom)
            zoom = target.zoom
        return out, PtzPose(pan, tilt, zoom)

    def service(self, now_s: float) -> None:
        """Read replies, update the pose estimate, send the next message when due."""
        dt = 0.0 if self._last_service_s is None else now_s - self._last_service_s
        self._last_service_s = now_s
        goal = self._sent
        pan_rate, tilt_rate = self.unit.max_rates_radps
        est = self._estimate
        self._estimate = PtzPose(
            slew_toward(est.pan_rad, goal.pan_rad, pan_rate, dt),
            slew_toward(est.tilt_rad, goal.tilt_rad, tilt_rate, dt),
            slew_toward(est.zoom, goal.zoom, 0.5, dt),
        )
        data = self.line.read()
        if data:
            self._apply(self.unit.feed(data))
        if now_s - self._last_send_s < self.command_interval_s:
            return
        if not self._queue:
            moves, sent = self._moves(self._target)
            if moves:
                self._sent = sent
                self._queue.extend(moves)
            elif self.bidirectional and now_s - self._last_inquiry_s >= self.inquiry_interval_s:
                self._last_inquiry_s = now_s
                self._queue.extend(self.unit.inquire())
        if self._queue:
            msg = self._queue.popleft()
            if msg is not self._last_msg:
                self._retries = 0
            self._last_msg = msg
            self.line.write(msg.data)
            self.line.request(msg.reply_bytes)
            self._last_send_s = now_s

    def _apply(self, events: Sequence[tuple[str, float]]) -> None:
        est = self._estimate
        pan, tilt, zoom = est.pan_rad, est.tilt_rad, est.zoom
        for name, value in events:
            self.bidirectional = True
            if name == "pan":
                pan = value
            elif name == "tilt":
                tilt = value
            elif name == "zoom":
                zoom = value
            elif name == "error":
                self.last_error = f"camera reported error code 0x{int(value):02x}"
                log.warning("%s", self.last_error)
            elif name == "busy" and self._last_msg is not None and self._retries < self.max_retries:
                self._retries += 1
                self._queue.appendleft(self._last_msg)
        self._estimate = PtzPose(pan, tilt, zoom)

    def shutdown(self) -> None:
        """Centre, zoom out and power off (best effort, without pacing: the line is closing)."""
        for msg in self.unit.shutdown():
            self.line.write(msg.data)



# --------------------------------------------------------------------------------------------
# The CameraDriver
# --------------------------------------------------------------------------------------------


class PtzModelName(StrEnum):
    """Supported camera models."""

    EVI_D30 = "evi-d30"
    EVI_D70 = "evi-d70"
    VCC4 = "vc-c4"


@dataclass(frozen=True, slots=True)
class PtzCameraConfig:
    """Configuration of a real PTZ camera.

    ``video`` is an OpenCV source (device index, V4L2 path, stream URL); ``serial_url`` a pyserial
    port/URL for the control line, or None when the camera hangs on the robot's AUX port.
    ``hfov_wide_deg`` overrides the model's field of view at zoom 0 (calibrate it on the camera).
    ``queue_size`` frames are kept between polls (the oldest are dropped).
    """

    model: PtzModelName = PtzModelName.EVI_D30
    video: str | int = 0
    width_px: int = 320
    height_px: int = 240
    hfov_wide_deg: float | None = None
    serial_url: str | None = None
    inverted_mount: bool = False
    command_interval_s: float = 0.3
    queue_size: int = 16


def make_unit(model: PtzModelName, inverted: bool = False) -> PtzUnit:
    """The PTZ unit for a model name."""
    if model is PtzModelName.VCC4:
        return Vcc4Ptz(inverted=inverted)
    return ViscaPtz(EVI_D70 if model is PtzModelName.EVI_D70 else EVI_D30, inverted=inverted)


class PtzCameraDriver:
    """A real PTZ camera as a :class:`~agent.ports.CameraDriver`: frames in, pointing out.

    A worker thread grabs frames, services the control line and queues each frame with the
    pan/tilt/zoom the camera had at that moment and its stamp from ``clock``.
    """

    def __init__(
        self,
        config: PtzCameraConfig,
        line: ControlLine,
        frames: Frames,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        unit = make_unit(config.model, config.inverted_mount)
        hfov = (
            math.radians(config.hfov_wide_deg)
            if config.hfov_wide_deg is not None
            else unit.hfov_wide_rad
        )
        self.camera = CameraModel(
            width_px=config.width_px,
            height_px=config.height_px,
            hfov_wide_rad=hfov,
            zoom_ratio=unit.zoom_ratio,
        )
        self.controller = PtzController(line, unit, config.command_interval_s)
        self._line = line
        self._frames = frames
        self._clock = clock
        self._out: collections.deque[CameraFrame] = collections.deque(maxlen=config.queue_size)
        self._lock = threading.Lock()
        self._fault: str | None = None
        self._closed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ptz-camera", daemon=True)
        self._thread.start()

    @classmethod
    def open(
        cls,
        config: PtzCameraConfig,
        aux: AuxControlLine | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> PtzCameraDriver:
        """Open the camera and its control line: ``config.serial_url`` if set, else ``aux``.

        Raises DeviceNotFound when the video device or the serial port is missing.
        """
        line: ControlLine
        if config.serial_url is not None:
            line = SerialControlLine(config.serial_url)
        elif aux is not None:
            line = aux
        else:
            raise DriverError("PTZ camera needs serial_url in its config or the robot's AUX port")
        try:
            frames = FrameSource(config.video, config.width_px, config.height_px)
        except DriverError:
            line.close()
            raise
        return cls(config, line, frames, clock)

    @property
    def fault(self) -> str | None:
        return self._fault or self.controller.last_error

    def point(self, pan_rad: float, tilt_rad: float, zoom: float) -> None:
        """Aim the camera: pan CCW-positive from the robot's heading, zoom in [0, 1]."""
        self.controller.set_target(PtzPose(pan_rad, tilt_rad, zoom))

    @property
    def pose(self) -> PtzPose:
        """Current camera pose estimate (reported by the camera when its answers arrive)."""
        return self.controller.pose

    def poll(self) -> list[CameraFrame | DetectionSet]:
        """The frames taken since the last poll, oldest first (at most ``queue_size``).

        Only :class:`~agent.types.CameraFrame`: this camera detects nothing itself (the type is
        the port's, whose list is invariant).
        """
        with self._lock:
            out: list[CameraFrame | DetectionSet] = list(self._out)
            self._out.clear()
        return out

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception as e:  # the worker must survive a bad frame or a line hiccup
                self._fault = f"camera worker: {e}"
                log.exception("camera worker step failed")
                self._stop.wait(0.5)

    def _step(self) -> None:
        image = self._frames.read()
        now = self._clock()
        self.controller.service(now)
        if image is None:
            self._fault = "no frame from the camera"
            self._stop.wait(0.1)
            return
        self._fault = None
        pose = self.controller.pose
        image.flags.writeable = False
        frame = CameraFrame(now, image, self.camera, pose.pan_rad, pose.tilt_rad, pose.zoom)
        with self._lock:
            self._out.append(frame)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            self.controller.shutdown()
        except Exception as e:  # closing must not raise: the camera is being abandoned anyway
            log.warning("PTZ shutdown failed: %s", e)
        self._frames.close()
        self._line.close()
