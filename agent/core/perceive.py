"""The perception stage: camera frames into evader detections, with the tick's laser scan.

The same code on a robot, in multi-process simulation and in lock-step: the camera driver
only yields images with the pan/tilt/zoom they were taken at, and here each frame goes
through the marker detector together with the newest laser scan the agent holds (this
tick's, else the last one), so a marker seen by the camera gets its range from the laser
wherever the agent runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Protocol

from agent.estimation.perception.detector import MarkerDetector
from agent.estimation.perception.markers import MarkerConfig
from agent.types import CameraFrame, DetectionSet, LaserScan


class Perception(Protocol):
    """Turns one camera frame (and the laser scan that goes with it) into a detection set."""

    def detect(self, frame: CameraFrame, scan: LaserScan | None) -> DetectionSet: ...


@dataclass(frozen=True, slots=True)
class MarkerPerception:
    """The colour-marker detector of :mod:`agent.estimation.perception` on each frame.

    With several evaders, ``markers`` holds each one's marker (evader k wears ``markers[k]``,
    a hue of its own): every frame goes through each, and each detection names its evader."""

    marker: MarkerConfig = field(default_factory=MarkerConfig)
    max_range_m: float = 8.0  # the camera's useful range: the footprint a miss clears
    markers: tuple[MarkerConfig, ...] = ()

    def detect(self, frame: CameraFrame, scan: LaserScan | None) -> DetectionSet:
        if not self.markers:
            return self._detect(frame, scan, self.marker)
        sets = [self._detect(frame, scan, m) for m in self.markers]
        found = tuple(replace(d, evader=k) for k, s in enumerate(sets) for d in s.detections)
        return replace(sets[0], detections=found)

    def _detect(self, frame: CameraFrame, scan: LaserScan | None, marker: MarkerConfig) -> DetectionSet:
        return MarkerDetector(frame.optics, marker).detect(
            frame.image, frame.pan_rad, frame.zoom, scan=scan, stamp_s=frame.stamp_s,
            max_range_m=self.max_range_m, tilt_rad=frame.tilt_rad,
        )


def detect(
    frames: tuple[CameraFrame, ...], scan: LaserScan | None, perception: Perception
) -> tuple[DetectionSet, ...]:
    """One detection set per frame (an empty one is a negative observation)."""
    return tuple(perception.detect(f, scan) for f in frames)
