"""Team messages and their msgpack codec.

Every message is a msgpack map with a protocol version ``v``, a ``type``, the ``game`` id,
the sender ``from`` (``"pursuer/1"``) and the sender's timestamp ``t`` (s; sim time in
simulation). Decoding validates every field; anything malformed, from another game or of an
unknown version raises :class:`MessageError`, which receivers count and drop.
Positions are in the team frame (``frame`` = ``"team"``), metres and radians.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

from agent.types import Pose2, RobotId, Role

# 2: EvaderReport footprints in metres (no cell indices), bearing-only sightings;
# 3: EvaderReport carries the tracked velocity
PROTOCOL_VERSION = 3
MAX_MESSAGE_BYTES = 1 << 20
MAX_MAP_CELLS = 4096 * 4096  # a 200 m square at 5 cm; bounds the decompressed size


class MessageError(ValueError):
    """A received payload is not a valid message of this protocol."""


@dataclass(frozen=True, slots=True)
class RobotState:
    """A robot's own estimate of itself, published every tick.

    ``phase`` is what the robot is doing (search, pursue, flee, hide, wander, idle, stopped);
    ``target`` the point it drives to; ``avoiding`` the robot it is going round on a limit
    cycle (the dynamic role rule: that one keeps its course), if any.
    """

    sender: RobotId
    stamp_s: float
    pose: Pose2
    v_mps: float
    w_radps: float
    phase: str
    target: tuple[float, float] | None = None
    avoiding: RobotId | None = None


@dataclass(frozen=True, slots=True)
class EvaderReport:
    """What one pursuer's camera saw this frame: the evader (with covariance) or nothing.

    Non-detections matter too (they clear belief), so ``position`` is None when the evader was
    not seen; ``observer`` and the camera's ``fov_rad``/``range_m``/``pan_rad`` describe the
    footprint that was looked at, in metres and radians: each receiver casts it on its own
    belief cells (grids differ between robots once maps are built, so no cell indices cross
    the wire). A detection without a range (the laser did not see the marker's body) is
    bearing-only: ``position`` None, ``bearing_rad`` the team-frame bearing from the observer
    with its standard deviation ``sigma_bearing_rad``. A report from the tracker carries the
    evader track's mean (``position`` and ``velocity_mps``, m/s) and position covariance.
    """

    sender: RobotId
    stamp_s: float
    observer: Pose2
    position: tuple[float, float] | None
    covariance: tuple[float, float, float, float] | None = None
    pan_rad: float = 0.0
    fov_rad: float = math.radians(60.0)
    range_m: float = 8.0
    bearing_rad: float | None = None
    sigma_bearing_rad: float = 0.0
    velocity_mps: tuple[float, float] | None = None


@dataclass(frozen=True, slots=True)
class GameOver:
    """The game has ended; every robot stops where it is.

    ``reason`` is ``capture``, ``timeout``, ``abort`` or ``explored`` (an exploration-only
    game reached its coverage target); ``captured_by`` names the pursuer
    within r_s (None unless captured); ``distance_m`` is the announcer's measured distance.
    """

    sender: RobotId
    stamp_s: float
    reason: str
    captured_by: RobotId | None = None
    distance_m: float | None = None


@dataclass(frozen=True, slots=True)
class MapUpdate:
    """A robot's SLAM occupancy map in the team frame (the whole map: small when compressed).

    ``logodds`` is an int8 array (rows from the lowest y) of the occupancy log-odds times
    :data:`MAP_LOGODDS_SCALE`; cell (row, col) has its lower-left corner at
    (``origin_x_m + col * resolution_m``, ``origin_y_m + row * resolution_m``). On the wire
    the array is zlib-compressed; corridors and rooms compress to a few tens of kB.
    """

    sender: RobotId
    stamp_s: float
    resolution_m: float
    origin_x_m: float
    origin_y_m: float
    logodds: NDArray[np.int8]

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, MapUpdate)
            and (self.sender, self.stamp_s, self.resolution_m, self.origin_x_m, self.origin_y_m)
            == (other.sender, other.stamp_s, other.resolution_m, other.origin_x_m, other.origin_y_m)
            and np.array_equal(self.logodds, other.logodds)
        )

    __hash__ = None  # type: ignore[assignment]


MAP_LOGODDS_SCALE = 16.0  # int8 units per log-odds unit: +-127 covers the mapper's +-4 clamp

Message = RobotState | EvaderReport | GameOver | MapUpdate
_PHASES = ("search", "pursue", "flee", "hide", "idle", "stopped", "wander")
_REASONS = ("capture", "timeout", "abort", "explored")


def encode(msg: Message, game: str) -> bytes:
    """Serialize a message for ``game``."""
    head: dict[str, Any] = {"v": PROTOCOL_VERSION, "game": game, "from": str(msg.sender), "t": msg.stamp_s}
    if isinstance(msg, RobotState):
        body: dict[str, Any] = {
            "type": "state",
            "pose": [msg.pose.x_m, msg.pose.y_m, msg.pose.theta_rad],
            "vel": [msg.v_mps, msg.w_radps],
            "phase": msg.phase,
            "target": list(msg.target) if msg.target is not None else None,
            "avoiding": str(msg.avoiding) if msg.avoiding is not None else None,
            "frame": "team",
        }
    elif isinstance(msg, EvaderReport):
        body = {
            "type": "evader",
            "observer": [msg.observer.x_m, msg.observer.y_m, msg.observer.theta_rad],
            "pos": list(msg.position) if msg.position is not None else None,
            "cov": list(msg.covariance) if msg.covariance is not None else None,
            "cam": [msg.pan_rad, msg.fov_rad, msg.range_m],
            "bearing": [msg.bearing_rad, msg.sigma_bearing_rad] if msg.bearing_rad is not None else None,
            "vel": list(msg.velocity_mps) if msg.velocity_mps is not None else None,
            "frame": "team",
        }
    elif isinstance(msg, MapUpdate):
        h, w = msg.logodds.shape
        body = {
            "type": "map",
            "res": msg.resolution_m,
            "origin": [msg.origin_x_m, msg.origin_y_m],
            "size": [w, h],
            "cells": zlib.compress(np.ascontiguousarray(msg.logodds, dtype=np.int8).tobytes(), 6),
            "frame": "team",
        }
    else:
        body = {
            "type": "game_over",
            "reason": msg.reason,
            "by": str(msg.captured_by) if msg.captured_by is not None else None,
            "dist": msg.distance_m,
        }
    return msgpack.packb(head | body, use_bin_type=True)


def _num(d: dict[str, Any], key: str) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MessageError(f"field {key!r} must be a finite number, got {v!r}")
    return float(v)


def _vec(d: dict[str, Any], key: str, n: int, optional: bool = False) -> tuple[float, ...] | None:
    v = d.get(key)
    if v is None and optional:
        return None
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise MessageError(f"field {key!r} must be a list of {n} numbers, got {v!r}")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise MessageError(f"field {key!r} must hold finite numbers, got {x!r}")
    return tuple(float(x) for x in v)


def _robot(text: Any, key: str) -> RobotId:
    if not isinstance(text, str):
        raise MessageError(f"field {key!r} must name a robot, got {text!r}")
    try:
        rid = RobotId.parse(text)
    except ValueError as e:
        raise MessageError(f"field {key!r}: {text!r} is not a robot id") from e
    if rid.role is Role.OBJECT:
        raise MessageError(f"field {key!r}: {text!r} is a tracked object, not a robot")
    return rid


def decode(payload: bytes, game: str) -> Message:
    """Parse and validate one message for ``game``; raises :class:`MessageError`."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message of {len(payload)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise MessageError(f"not msgpack: {e}") from e
    if not isinstance(d, dict):
        raise MessageError("message must be a map")
    if d.get("v") != PROTOCOL_VERSION:
        raise MessageError(f"unsupported protocol version {d.get('v')!r}")
    if d.get("game") != game:
        raise MessageError(f"message for game {d.get('game')!r}, not {game!r}")
    sender = _robot(d.get("from"), "from")
    t = _num(d, "t")
    kind = d.get("type")
    if kind == "state":
        x, y, th = _vec(d, "pose", 3)  # type: ignore[misc]
        v, w = _vec(d, "vel", 2)  # type: ignore[misc]
        phase = d.get("phase")
        if phase not in _PHASES:
            raise MessageError(f"unknown phase {phase!r}")
        target = _vec(d, "target", 2, optional=True)
        avoiding = d.get("avoiding")
        avoided = _robot(avoiding, "avoiding") if avoiding is not None else None
        return RobotState(sender, t, Pose2(x, y, th), v, w, phase, target, avoided)  # type: ignore[arg-type]
    if kind == "evader":
        ox, oy, oth = _vec(d, "observer", 3)  # type: ignore[misc]
        pos = _vec(d, "pos", 2, optional=True)
        cov = _vec(d, "cov", 4, optional=True)
        pan, fov, rng = _vec(d, "cam", 3)  # type: ignore[misc]
        bearing = _vec(d, "bearing", 2, optional=True)
        b: float | None = None
        sb = 0.0
        if bearing is not None:
            b, sb = bearing
        vel = _vec(d, "vel", 2, optional=True)
        return EvaderReport(sender, t, Pose2(ox, oy, oth), pos, cov, pan, fov, rng, b, sb, vel)  # type: ignore[arg-type]
    if kind == "game_over":
        reason = d.get("reason")
        if reason not in _REASONS:
            raise MessageError(f"unknown game-over reason {reason!r}")
        by = d.get("by")
        dist = d.get("dist")
        return GameOver(
            sender,
            t,
            reason,
            _robot(by, "by") if by is not None else None,
            _num(d, "dist") if dist is not None else None,
        )
    if kind == "map":
        return _decode_map(d, sender, t)
    raise MessageError(f"unknown message type {kind!r}")


def _decode_map(d: dict[str, Any], sender: RobotId, t: float) -> MapUpdate:
    res = _num(d, "res")
    if not 0.005 <= res <= 1.0:
        raise MessageError(f"map resolution {res} m is out of range")
    ox, oy = _vec(d, "origin", 2)  # type: ignore[misc]
    size = d.get("size")
    if (
        not isinstance(size, list)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
        or size[0] * size[1] > MAX_MAP_CELLS
    ):
        raise MessageError(f"field 'size' must be [width, height] within {MAX_MAP_CELLS} cells, got {size!r}")
    w, h = size
    packed = d.get("cells")
    if not isinstance(packed, bytes):
        raise MessageError("field 'cells' must be zlib-compressed bytes")
    try:
        z = zlib.decompressobj()
        raw = z.decompress(packed, w * h + 1)  # bounded: never inflates more than the map
    except zlib.error as e:
        raise MessageError(f"map cells: {e}") from e
    if len(raw) != w * h or not z.eof:
        raise MessageError(f"map cells hold {len(raw)} bytes, expected {w * h}")
    cells = np.frombuffer(raw, dtype=np.int8).reshape(h, w)
    return MapUpdate(sender, t, res, ox, oy, cells)
