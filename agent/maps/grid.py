"""Occupancy grids: the one map representation shared by the world, planning and mapping.

Orientation (fixed, tested): ``data[row, col]`` with row 0 at ``origin_y_m`` (the bottom
of the map, as in a ROS ``OccupancyGrid`` message) and col 0 at ``origin_x_m``. The centre of
cell (row, col) is ``origin + ((col + 0.5) * res, (row + 0.5) * res)``. Values follow ROS:
-1 unknown, 0 free, 100 occupied.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.types import Pose2

UNKNOWN = -1
FREE = 0
OCCUPIED = 100


@dataclass(frozen=True, slots=True)
class NamedPose:
    """A labelled pose from a map file (ARIA ``RobotHome``/``Goal`` cairns)."""

    kind: str
    label: str
    pose: Pose2


@dataclass(frozen=True, slots=True)
class OccupancyGrid:
    """A 2-D occupancy grid with metric placement; ``data`` is read-only."""

    data: NDArray[np.int8]
    resolution_m: float
    origin_x_m: float
    origin_y_m: float
    name: str = ""
    poses: tuple[NamedPose, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.data.ndim != 2 or self.data.dtype != np.int8:
            raise ValueError("grid data must be a 2-D int8 array")
        if not self.resolution_m > 0:
            raise ValueError(f"resolution must be positive, got {self.resolution_m}")
        self.data.flags.writeable = False

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape

    @property
    def width_m(self) -> float:
        return self.data.shape[1] * self.resolution_m

    @property
    def height_m(self) -> float:
        return self.data.shape[0] * self.resolution_m

    def occupied(self) -> NDArray[np.bool_]:
        return self.data >= 50

    def free(self) -> NDArray[np.bool_]:
        return self.data == FREE

    def to_cell(
        self, x_m: NDArray[np.float64] | float, y_m: NDArray[np.float64] | float
    ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """(row, col) indices of the cells holding the points (may lie outside the grid)."""
        col = np.floor((np.asarray(x_m) - self.origin_x_m) / self.resolution_m).astype(np.intp)
        row = np.floor((np.asarray(y_m) - self.origin_y_m) / self.resolution_m).astype(np.intp)
        return row, col

    def cell_center(
        self, row: NDArray[np.intp] | int, col: NDArray[np.intp] | int
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Metric centre (x, y) of cells."""
        x = self.origin_x_m + (np.asarray(col) + 0.5) * self.resolution_m
        y = self.origin_y_m + (np.asarray(row) + 0.5) * self.resolution_m
        return x, y

    def inside(self, row: NDArray[np.intp], col: NDArray[np.intp]) -> NDArray[np.bool_]:
        h, w = self.data.shape
        return (row >= 0) & (row < h) & (col >= 0) & (col < w)

    def pose(self, label: str) -> Pose2 | None:
        """The first named pose with this label, if the map file had one."""
        for p in self.poses:
            if p.label == label:
                return p.pose
        return None


def rasterize_segments(
    occ: NDArray[np.bool_],
    segments_m: NDArray[np.float64],
    origin_x_m: float,
    origin_y_m: float,
    resolution_m: float,
) -> None:
    """Mark every cell crossed by each segment ``[x1, y1, x2, y2]`` (metres) in ``occ``.

    Samples each segment at a quarter cell, which marks every crossed cell of a grid with
    this resolution (a 4-connected trace is not needed for ray casting at half a cell).
    """
    if len(segments_m) == 0:
        return
    h, w = occ.shape
    for x1, y1, x2, y2 in segments_m:
        n = max(2, int(np.hypot(x2 - x1, y2 - y1) / (resolution_m * 0.25)) + 2)
        t = np.linspace(0.0, 1.0, n)
        col = np.floor((x1 + (x2 - x1) * t - origin_x_m) / resolution_m).astype(np.intp)
        row = np.floor((y1 + (y2 - y1) * t - origin_y_m) / resolution_m).astype(np.intp)
        ok = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        occ[row[ok], col[ok]] = True
