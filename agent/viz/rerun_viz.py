"""Rerun adapter: draws the core's visual items, and the shared map, into a recording.

Every process of a game logs into the same (application id, recording id) pair, the game id,
so the viewer merges the world and every agent into one view. Timelines: ``tick`` (the
process's control cycle) and ``sim_time``/``robot_time`` (seconds). The map is drawn in a 2-D
view with +y up (a static y-flip on ``world``). Logging is asynchronous in the SDK; any error
is caught by the runner so visualization never breaks the loop.
"""

from __future__ import annotations

import logging

import numpy as np
import rerun as rr

from agent.maps.grid import OccupancyGrid
from agent.viz.events import VizGrid, VizItem, VizLines, VizPoints, VizScalar, VizText
from agent.viz.sink import RerunSink

log = logging.getLogger(__name__)

APP_ID = "pe-agent"


def open_stream(recording_id: str, sink: RerunSink) -> tuple[rr.RecordingStream, str | None] | None:
    """A recording stream attached to ``sink``; returns it and the URL when serving (callers
    go through :func:`agent.viz.sink.open_recording`, which avoids importing Rerun)."""
    if not sink.enabled:
        return None
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    url = None
    if sink.serve:
        url = rec.serve_grpc()
    elif sink.spawn:
        rec.spawn()
    elif sink.connect_url:
        rec.connect_grpc(sink.connect_url)
    elif sink.save_path:
        rec.save(sink.save_path)
    rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    return rec, url


def log_map(rec: rr.RecordingStream, grid: OccupancyGrid, path: str = "world/map") -> None:
    """The known map as a static segmentation image in metres (0 unknown, 1 free, 2 wall)."""
    classes = np.zeros(grid.shape, dtype=np.uint8)
    classes[grid.data == 0] = 1
    classes[grid.data >= 50] = 2
    rec.log(
        path,
        rr.AnnotationContext(
            [(0, "unknown", (90, 90, 90)), (1, "free", (235, 235, 235)), (2, "wall", (30, 30, 30))]
        ),
        static=True,
    )
    rec.log(
        path,
        rr.Transform3D(
            translation=[grid.origin_x_m, grid.origin_y_m, 0.0],
            scale=[grid.resolution_m, grid.resolution_m, 1.0],
        ),
        static=True,
    )
    rec.log(f"{path}/cells", rr.SegmentationImage(classes, draw_order=-10.0), static=True)


def grid_rgba(g: VizGrid) -> np.ndarray:
    """(height, width, 4) RGBA image of a grid item, row 0 at the lowest y like the map."""
    v = np.frombuffer(g.pixels, dtype=np.uint8).reshape(g.height, g.width)
    out = np.zeros((g.height, g.width, 4), dtype=np.uint8)
    if g.style == "occupancy":
        out[..., :3] = (255 - v)[..., None]
        out[..., 3] = np.where(np.abs(v.astype(np.int16) - 128) <= 2, 0, 255)
    else:
        out[..., 0], out[..., 1], out[..., 3] = 255, 60, v
    return out


class RerunViz:
    """The runner's :class:`agent.runtime.Visualizer` on a Rerun recording stream."""

    def __init__(self, rec: rr.RecordingStream, time_name: str = "sim_time") -> None:
        self.rec = rec
        self.time_name = time_name

    def log(self, tick: int, now: float, items: tuple[VizItem, ...]) -> None:
        if not items:
            return
        rec = self.rec
        rec.set_time("tick", sequence=tick)
        rec.set_time(self.time_name, duration=now)
        for it in items:
            if isinstance(it, VizPoints):
                rec.log(
                    it.path,
                    rr.Points2D(
                        list(it.positions),
                        radii=it.radius_m,
                        colors=[it.color],
                        labels=list(it.labels) or None,
                    ),
                )
            elif isinstance(it, VizLines):
                rec.log(
                    it.path,
                    rr.LineStrips2D([list(s) for s in it.strips], radii=it.width_m / 2, colors=[it.color]),
                )
            elif isinstance(it, VizText):
                rec.log(it.path, rr.TextLog(it.text, level=it.level))
            elif isinstance(it, VizScalar):
                rec.log(it.path, rr.Scalars(it.value))
            elif isinstance(it, VizGrid):
                rec.log(
                    it.path,
                    rr.Transform3D(
                        translation=[it.origin_x_m, it.origin_y_m, 0.0],
                        scale=[it.resolution_m, it.resolution_m, 1.0],
                    ),
                )
                order = -8.0 if it.style == "heat" else -9.0  # above the known map (-10)
                rec.log(f"{it.path}/cells", rr.Image(grid_rgba(it), draw_order=order))

    def close(self) -> None:
        self.rec.flush(timeout_sec=2.0)
