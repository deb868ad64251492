"""Visualization items the core emits; adapters (Rerun, none) draw them.

Pure data so the core stays free of I/O; entity paths follow ``world/...`` for things in the
team frame and ``events`` for the text log.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class VizPoints:
    path: str
    positions: tuple[tuple[float, float], ...]
    radius_m: float
    color: tuple[int, int, int]
    labels: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class VizLines:
    path: str
    strips: tuple[tuple[tuple[float, float], ...], ...]
    color: tuple[int, int, int]
    width_m: float = 0.03


@dataclass(frozen=True, slots=True)
class VizText:
    path: str
    text: str
    level: str = "INFO"


@dataclass(frozen=True, slots=True)
class VizScalar:
    path: str
    value: float


@dataclass(frozen=True, slots=True)
class VizGrid:
    """A scalar field on a regular grid in the team frame, e.g. the evader belief.

    ``pixels`` holds ``height * width`` bytes, row-major, row 0 at the lowest y: cell (row, col)
    covers the square of side ``resolution_m`` whose lower-left corner is
    (``origin_x_m + col * resolution_m``, ``origin_y_m + row * resolution_m``). Values are
    0..255 on a linear scale of ``0..max_value`` (probability per cell for the belief), so
    the item stays small, hashable and comparable. ``style`` says how to draw it: ``heat``
    (transparent to red by value, over the map) or ``occupancy`` (occupancy probability:
    white free, black occupied, unknown transparent).
    """

    path: str
    pixels: bytes
    width: int
    height: int
    resolution_m: float
    origin_x_m: float
    origin_y_m: float
    max_value: float = 1.0
    style: str = "heat"


VizItem = VizPoints | VizLines | VizText | VizScalar | VizGrid
