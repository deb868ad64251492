"""The events log's rows that follow from one tick's change of an agent's state, and the
downscaled camera images the viewer shows.

Pure functions of (state before, state after): the runner calls :func:`transitions` after each
step when a visualizer is attached, so the core need not know about the log. Map merges are
emitted where they happen, with :func:`agent.viz.events.event` and ``GameEvent.MAP_MERGE``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.types import Phase
from agent.viz.events import GameEvent, VizImage, VizText, event

if TYPE_CHECKING:
    from agent.core.state import AgentState

CAMERA_WIDTH_PX = 160  # the viewer's camera panes are small: 160 px wide keeps a 10-min game ~10 MB
CAMERA_PERIOD_S = 0.5  # 2 Hz: enough to see what the pursuer sees, a fraction of its frame rate


def _xy(p: tuple[float, float] | None) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f}) m" if p is not None else "(unknown)"


def transitions(before: AgentState, after: AgentState) -> tuple[VizText, ...]:
    """Sightings, evader lost, capture or game over, peers lost and found, between two states."""
    who = str(after.ctx.me)
    out: list[VizText] = []
    at = _xy(after.evader.position)
    if before.phase is Phase.SEARCH and after.phase is Phase.PURSUE:
        out.append(event(GameEvent.SIGHTING, who, f"sees the evader at {at}"))
    elif before.phase is Phase.PURSUE and after.phase is Phase.SEARCH:
        out.append(event(GameEvent.EVADER_LOST, who, f"lost the evader, last at {at}"))
    over = after.game_over
    if over is not None and before.game_over is None:
        if over.reason == "capture":
            d = f" at d={over.distance_m:.2f} m" if over.distance_m is not None else ""
            out.append(event(GameEvent.CAPTURE, who, f"capture by {over.captured_by}{d}, "
                                                     f"announced by {over.sender}"))
        else:
            text = f"game over ({over.reason}), announced by {over.sender}"
            out.append(event(GameEvent.GAME_OVER, who, text))
    lost, was_lost = after.peers.lost, before.peers.lost
    for r in sorted(lost - was_lost):
        out.append(event(GameEvent.PEER_LOST, who, f"lost {r}"))
    for r in sorted(was_lost - lost):
        out.append(event(GameEvent.PEER_FOUND, who, f"{r} is back"))
    for r in sorted(after.peers.states.keys() - before.peers.states.keys() - was_lost):
        out.append(event(GameEvent.PEER_FOUND, who, f"hears {r}"))
    links = after.frames.links
    for r in sorted(links.keys() - before.frames.links.keys()):  # unknown starts: a frame linked
        link = links[r]
        t = link.transform
        out.append(event(GameEvent.MAP_MERGE, who, f"merged {r}'s frame ({link.source.value}, score "
                                                   f"{link.score:.2f}): ({t.x_m:.2f}, {t.y_m:.2f}) m, "
                                                   f"{math.degrees(t.theta_rad):.1f} deg"))
    return tuple(out)


def camera_image(path: str, bgr: NDArray[np.uint8], width_px: int = CAMERA_WIDTH_PX) -> VizImage:
    """A camera frame (H x W x 3 BGR) as a small RGB image ``width_px`` wide (never enlarged)."""
    h, w = bgr.shape[:2]
    if w > width_px:
        size = (width_px, max(1, round(h * width_px / w)))
        bgr = np.asarray(cv2.resize(bgr, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    return VizImage(path, rgb.tobytes(), rgb.shape[1], rgb.shape[0])
