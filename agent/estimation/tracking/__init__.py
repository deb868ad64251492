"""Tracking moving objects (the evader among people) with the JPDA filter.

Split along the math as Stone Soup splits it: the exact association marginals
(:mod:`.jpda`), the motion model and prediction (:mod:`.predict`), the JPDA update with
gating (:mod:`.update`), track initiation, confirmation, deletion and the evader's identity
(:mod:`.manage`), what a sensor could have seen (:mod:`.views`), the laser's moving-object
measurements (:mod:`.moving`); :mod:`.tracker` is the one entry point per tick.
"""

from agent.estimation.tracking.jpda import jpda_marginals
from agent.estimation.tracking.moving import (
    MovingConfig,
    StaticMap,
    marker_measurement,
    moving_objects,
    static_from_grid,
    static_from_logodds,
    static_from_occupied,
)
from agent.estimation.tracking.tracker import evader, moving_obstacles, predict_to, step
from agent.estimation.tracking.tracks import (
    Measurement,
    MeasurementKind,
    Track,
    TrackerConfig,
    Tracks,
    TrackStatus,
)
from agent.estimation.tracking.views import CameraView, LaserView, camera_view, laser_view

__all__ = [
    "CameraView", "LaserView", "Measurement", "MeasurementKind", "MovingConfig", "StaticMap", "Track",
    "TrackStatus", "TrackerConfig", "Tracks", "camera_view", "evader", "jpda_marginals", "laser_view",
    "marker_measurement", "moving_objects", "moving_obstacles", "predict_to", "static_from_grid",
    "static_from_logodds", "static_from_occupied", "step",
]
