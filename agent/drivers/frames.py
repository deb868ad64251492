"""Camera frames from OpenCV: a device index, a V4L2 path, a video file or a stream URL.

:class:`Frames` is what the PTZ camera driver reads images from (a test can pass any object
with ``read``/``close``); :class:`FrameSource` is the OpenCV ``VideoCapture`` behind it on a
robot, resizing to the configured resolution.
"""

from __future__ import annotations

import os
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from agent.ports import DeviceNotFound


class Frames(Protocol):
    """Anything that yields BGR frames: OpenCV capture, a recording, a test fake."""

    def read(self) -> NDArray[np.uint8] | None:
        """The next frame (blocks up to one frame period), None if none could be read."""
        ...

    def close(self) -> None: ...


def parse_video_source(source: str | int) -> str | int:
    """``"0"`` or ``0`` → device index 0; anything else (V4L2 path, file, URL) unchanged."""
    if isinstance(source, int):
        return source
    return int(source) if source.strip().isdigit() else source


class FrameSource:
    """Frames from OpenCV ``VideoCapture``: a device index, a V4L2 path or a stream URL."""

    def __init__(self, source: str | int, width_px: int = 320, height_px: int = 240) -> None:
        import cv2

        src = parse_video_source(source)
        if isinstance(src, str) and src.startswith("/dev/") and not os.path.exists(src):
            raise DeviceNotFound(f"camera {src} does not exist (is the camera plugged in?)")
        self._cap = cv2.VideoCapture(src)
        if not self._cap.isOpened():
            self._cap.release()
            raise DeviceNotFound(
                f"no camera at {source!r}: give a device index (0), a V4L2 path (/dev/video0) "
                "or a stream URL"
            )
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width_px)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height_px)
        self.width_px = width_px
        self.height_px = height_px

    def read(self) -> NDArray[np.uint8] | None:
        """The next frame resized to the configured resolution, None on a failed grab."""
        import cv2

        ok, frame = self._cap.read()
        if not ok or frame is None:
            return None
        if frame.shape[1] != self.width_px or frame.shape[0] != self.height_px:
            frame = cv2.resize(frame, (self.width_px, self.height_px), interpolation=cv2.INTER_AREA)
        return np.asarray(frame, dtype=np.uint8)

    def close(self) -> None:
        self._cap.release()

