"""Visualization items the core emits; adapters (Rerun, none) draw them.

Pure data so the core stays free of I/O; entity paths follow ``world/...`` for things in the
team frame and ``events`` for the text log.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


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


@dataclass(frozen=True, slots=True)
class VizImage:
    """A small RGB image (e.g. a downscaled camera frame): ``pixels`` holds
    ``height * width * 3`` bytes, row-major, top row first, as a camera sees it."""

    path: str
    pixels: bytes
    width: int
    height: int


VizItem = VizPoints | VizLines | VizText | VizScalar | VizGrid | VizImage


class GameEvent(StrEnum):
    """The kinds of row in the viewer's events log (entity ``events/<kind>``)."""

    STARTED = "started"
    SIGHTING = "sighting"  # a pursuer sees the evader (search -> pursue)
    EVADER_LOST = "evader_lost"  # ... and loses it again (pursue -> search)
    CAPTURE = "capture"
    GAME_OVER = "game_over"  # the game ended without a capture (time-out, abort, explored)
    PEER_LOST = "peer_lost"
    PEER_FOUND = "peer_found"  # a teammate heard for the first time, or back after being lost
    MAP_MERGE = "map_merge"
    FAULT = "fault"  # a driver fault appeared or cleared


EVENTS_PATH = "events"

_LEVELS: dict[GameEvent, str] = {
    GameEvent.CAPTURE: "WARN",
    GameEvent.PEER_LOST: "WARN",
    GameEvent.EVADER_LOST: "WARN",
    GameEvent.FAULT: "WARN",
}


def event(kind: GameEvent, who: str, text: str, level: str | None = None) -> VizText:
    """One row of the events log: ``who`` (e.g. ``pursuer/1``) did or saw ``text``; the level
    defaults by kind (WARN for captures, losses and faults, else INFO)."""
    return VizText(f"{EVENTS_PATH}/{kind.value}", f"{who}: {text}", level or _LEVELS.get(kind, "INFO"))
