"""Rerun adapter: draws the core's visual items, and the shared map, into a recording.

Every process of a game logs into the same (application id, recording id) pair, the game id,
so the viewer merges the world and every agent into one view. Timelines: ``tick`` (the
process's control cycle) and ``sim_time``/``robot_time`` (seconds). The map is drawn in a 2-D
view with +y up (a static y-flip on ``world``). Logging is asynchronous in the SDK; any error
is caught by the runner so visualization never breaks the loop.

A viewer that cannot be reached (``--spawn`` with no ``rerun`` executable, ``--connect-viewer``
with nothing listening) is one warning and no recording: the game goes on. The layout is
:func:`agent.viz.blueprint.blueprint`; the grids the core draws under ``world/agents/<robot>/``
are logged as layers ``world/layers/<belief|team_map>/<robot>`` so the layout can hide them.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from agent.maps.grid import OccupancyGrid
from agent.viz.blueprint import LAYERS
from agent.viz.events import VizGrid, VizImage, VizItem, VizLines, VizPoints, VizScalar, VizText
from agent.viz.sink import RerunSink, viewer_executable

log = logging.getLogger(__name__)

APP_ID = "pe-agent"
CAMERA_JPEG_QUALITY = 80  # camera panes as JPEG: ~5 KB a frame instead of 58 KB raw


def viewer_listening(url: str, timeout_s: float = 1.0) -> bool:
    """Whether something accepts TCP connections at the viewer URL's host and port."""
    u = urlparse(url)
    try:
        with socket.create_connection((u.hostname or "127.0.0.1", u.port or 9876), timeout=timeout_s):
            return True
    except OSError:
        return False


def _spawn(rec: rr.RecordingStream, bp: rrb.Blueprint | None) -> bool:
    exe = viewer_executable()
    if exe is None:
        log.warning("no Rerun viewer found (not beside %s, not on PATH): playing without a viewer; "
                    "install rerun-sdk in this environment or use --save FILE.rrd", sys.executable)
        return False
    # the SDK starts 'rerun' from PATH: put the viewer's folder first for it
    folder = str(Path(exe).parent)
    if os.environ.get("PATH", "").split(os.pathsep)[0] != folder:
        os.environ["PATH"] = folder + os.pathsep + os.environ.get("PATH", "")
    try:
        rec.spawn(default_blueprint=bp)
    except Exception as e:
        log.warning("could not start the Rerun viewer (%s): playing without a viewer", e)
        return False
    return True


def open_stream(
    recording_id: str, sink: RerunSink, bp: rrb.Blueprint | None = None
) -> tuple[rr.RecordingStream, str | None] | None:
    """A recording stream attached to ``sink`` with the layout ``bp``; returns it and the URL
    when serving, or None (after one warning) when the viewer cannot be reached. Callers go
    through :func:`agent.viz.sink.open_recording`, which avoids importing Rerun."""
    if not sink.enabled:
        return None
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    url = None
    if sink.serve:
        url = rec.serve_grpc(default_blueprint=bp)
    elif sink.spawn:
        if not _spawn(rec, bp):
            return None
    elif sink.connect_url:
        if not viewer_listening(sink.connect_url):
            log.warning("no Rerun viewer listening at %s (--connect-viewer): playing without a viewer; "
                        "start one with 'rerun' first", sink.connect_url)
            return None
        rec.connect_grpc(sink.connect_url, default_blueprint=bp)
    elif sink.save_path:
        rec.save(sink.save_path, default_blueprint=bp)
    rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
    return rec, url


def close_stream(rec: rr.RecordingStream, timeout_s: float = 2.0) -> None:
    """Flush what is left; a viewer gone away is a warning, never an error."""
    try:
        rec.flush(timeout_sec=timeout_s)
    except Exception as e:
        log.warning("Rerun: could not flush the recording (%s)", e)


def layer_path(path: str) -> str:
    """Where a grid of the core's ``world/agents/<robot>/<layer>`` is logged:
    ``world/layers/<layer>/<robot>`` (other paths unchanged)."""
    parts = path.split("/")
    if len(parts) == 4 and parts[:2] == ["world", "agents"]:
        return f"{LAYERS}/{parts[3]}/{parts[2]}"
    return path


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


# viridis at five stops (perceptually uniform, readable by colour-blind people and in grey)
_VIRIDIS = np.array(
    [(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=np.float64
)
_HEAT_LUT = np.stack(
    [np.interp(np.arange(256), np.linspace(0, 255, len(_VIRIDIS)), _VIRIDIS[:, c]) for c in range(3)], 1
).astype(np.uint8)


def grid_rgba(g: VizGrid) -> np.ndarray:
    """(height, width, 4) RGBA image of a grid item, row 0 at the lowest y like the map:
    occupancy white free / black occupied / unknown transparent; heat on viridis, transparent
    at zero (the floor plan shows through) and more opaque where the value is higher."""
    v = np.frombuffer(g.pixels, dtype=np.uint8).reshape(g.height, g.width)
    out = np.zeros((g.height, g.width, 4), dtype=np.uint8)
    if g.style == "occupancy":
        out[..., :3] = (255 - v)[..., None]
        out[..., 3] = np.where(np.abs(v.astype(np.int16) - 128) <= 2, 0, 255)
    else:
        out[..., :3] = _HEAT_LUT[v]
        out[..., 3] = v
    return out


def _labels(it: VizPoints) -> tuple[list[str] | None, bool]:
    """The labels and whether they show: only the robots' own (estimated) poses show theirs,
    prefixed with the robot's name; goals, targets and tracks keep them for hover."""
    parts = it.path.split("/")
    if not it.labels:
        return None, False
    if parts[-1] == "role" and len(parts) >= 3:
        return [f"{parts[-2]} {t}" for t in it.labels], True
    return list(it.labels), False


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
                labels, show = _labels(it)
                rec.log(
                    it.path,
                    rr.Points2D(
                        list(it.positions), radii=it.radius_m, colors=[it.color], labels=labels,
                        show_labels=show,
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
            elif isinstance(it, VizImage):
                img = np.frombuffer(it.pixels, dtype=np.uint8).reshape(it.height, it.width, 3)
                rec.log(it.path, rr.Image(img).compress(jpeg_quality=CAMERA_JPEG_QUALITY))
            elif isinstance(it, VizGrid):
                path = layer_path(it.path)
                rec.log(
                    path,
                    rr.Transform3D(
                        translation=[it.origin_x_m, it.origin_y_m, 0.0],
                        scale=[it.resolution_m, it.resolution_m, 1.0],
                    ),
                )
                order = -8.0 if it.style == "heat" else -9.0  # above the known map (-10)
                rec.log(f"{path}/cells", rr.Image(grid_rgba(it), draw_order=order))

    def close(self) -> None:
        close_stream(self.rec)
