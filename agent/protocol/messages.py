"""Team messages and their msgpack codec.

Every message is a msgpack map with a protocol version ``v``, a ``type``, the ``game`` id,
the sender ``from`` (``"pursuer/1"``) and the sender's timestamp ``t`` (s; sim time in
simulation). Decoding validates every field; anything malformed, from another game or of an
unknown version raises :class:`MessageError`, which receivers count and drop.
Positions are in metres and radians, in the frame the message names: ``"team"`` (the team
frame of known start poses) or the sender's own id (its own SLAM frame, which starts at its
start pose: ``--unknown-starts``); a robot speaks only in the team frame or its own. A
:class:`FrameLink` says how one of the sender's teammates' frames maps into the sender's.

Decoding also rejects values no robot can send (:func:`check_plausible`, the bounds below):
negative ranges, fields of view outside (0, 2 pi], covariances that are not symmetric
positive semi-definite, speeds and positions beyond any building. Whatever the bytes,
:func:`decode` raises nothing but :class:`MessageError`, and its messages never print an
unbounded value (:func:`_show`).
"""

from __future__ import annotations

import math
import numbers
import reprlib
import zlib
from dataclasses import dataclass, replace
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

from agent.types import Pose2, RobotId, Role

# 2: EvaderReport footprints in metres (no cell indices), bearing-only sightings;
# 3: EvaderReport carries the tracked velocity;
# 4: positions name their frame (the team's or the sender's own), FrameLink; later within 4
#    (backward-compatible: absent means 0): which evader a report or capture is of (``evader``)
PROTOCOL_VERSION = 4
MAX_MESSAGE_BYTES = 1 << 20
MAX_MAP_CELLS = 4096 * 4096  # a 200 m square at 5 cm; bounds the decompressed size

# What a robot can send: values beyond these are forged or corrupt, never measured.
MAX_POSITION_M = 1e5  # no building is 100 km across (positions, targets, map origins, distances)
MAX_SENSOR_RANGE_M = 100.0  # beyond any camera or laser on the robots (a SICK LMS reaches 80 m)
MIN_SENSOR_RANGE_M = 0.5  # a camera range shorter than the robot itself is no footprint to cast
MAX_SPEED_MPS = 20.0  # far above any ground robot's or walker's speed
MAX_TURN_RADPS = 20.0  # about three turns a second, four times a Pioneer's limit
MAX_ANGLE_RAD = 1e3  # headings are wrapped; this leaves slack for an unwrapped one, not 1e300
MAX_VARIANCE_M2 = 1e4  # a 100 m standard deviation says nothing about where the evader is
MAX_SIGMA_BEARING_RAD = 2.0 * math.pi  # a bearing spread wider than a full turn says nothing
MAX_STAMP_S = 1e11  # beyond the year 5000 on a Unix clock (sim time starts at 0)
MIN_MAP_RESOLUTION_M = 0.005  # finer than any laser resolves
MAX_MAP_RESOLUTION_M = 1.0  # coarser than a door: not a map a robot could plan on
MAX_ROBOT_NUMBER = 1000  # DESIGN plans teams of up to 20 robots: ids are small
_SYMMETRY_TOL = 1e-6  # relative: covariances are computed in floating point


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
    frame: RobotId | None = None  # None: the team frame; else the sender's own frame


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
    frame: RobotId | None = None  # None: the team frame; else the sender's own frame
    evader: int = 0  # which evader (its marker colour): the number of evader/<n>


@dataclass(frozen=True, slots=True)
class GameOver:
    """The game has ended; every robot stops where it is.

    ``reason`` is ``capture``, ``timeout``, ``abort`` or ``explored`` (an exploration-only
    game reached its coverage target); ``captured_by`` names the pursuer
    within r_s (None unless captured); ``distance_m`` is the announcer's measured distance.
    With several evaders a capture names the evader (``evader``, the number of evader/<n>): it
    leaves the game, which ends with the last one's capture.
    """

    sender: RobotId
    stamp_s: float
    reason: str
    captured_by: RobotId | None = None
    distance_m: float | None = None
    evader: int = 0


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
    frame: RobotId | None = None  # None: the team frame; else the sender's own frame

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, MapUpdate)
            and (self.sender, self.stamp_s, self.resolution_m, self.origin_x_m, self.origin_y_m, self.frame)
            == (other.sender, other.stamp_s, other.resolution_m, other.origin_x_m, other.origin_y_m,
                other.frame)
            and np.array_equal(self.logodds, other.logodds)
        )

    __hash__ = None  # type: ignore[assignment]


MAP_LOGODDS_SCALE = 16.0  # int8 units per log-odds unit: +-127 covers the mapper's +-4 clamp


@dataclass(frozen=True, slots=True)
class FrameLink:
    """The sender's accepted transform from teammate ``peer``'s own frame into its own:
    p_sender = R(theta_rad) p_peer + (x_m, y_m). ``score`` in [0, 1] is the evidence's
    (registration verification or rendezvous fit); ``source`` how it was found ("map",
    "rendezvous" or "composed"). Teammates compose links into frames they have no direct
    transform for; the simulator scores them against the truth."""

    sender: RobotId
    stamp_s: float
    peer: RobotId
    x_m: float
    y_m: float
    theta_rad: float
    score: float
    source: str = "map"


Message = RobotState | EvaderReport | GameOver | MapUpdate | FrameLink
_PHASES = ("search", "pursue", "flee", "hide", "idle", "stopped", "wander")
_REASONS = ("capture", "timeout", "abort", "explored")
_LINK_SOURCES = ("map", "rendezvous", "composed")


def _frame_text(frame: RobotId | None) -> str:
    return "team" if frame is None else str(frame)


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
            "frame": _frame_text(msg.frame),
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
            "frame": _frame_text(msg.frame),
            "evader": msg.evader,
        }
    elif isinstance(msg, MapUpdate):
        h, w = msg.logodds.shape
        body = {
            "type": "map",
            "res": msg.resolution_m,
            "origin": [msg.origin_x_m, msg.origin_y_m],
            "size": [w, h],
            "cells": zlib.compress(np.ascontiguousarray(msg.logodds, dtype=np.int8).tobytes(), 6),
            "frame": _frame_text(msg.frame),
        }
    elif isinstance(msg, FrameLink):
        body = {
            "type": "frame_link",
            "peer": str(msg.peer),
            "transform": [msg.x_m, msg.y_m, msg.theta_rad],
            "score": msg.score,
            "source": msg.source,
        }
    else:
        body = {
            "type": "game_over",
            "reason": msg.reason,
            "by": str(msg.captured_by) if msg.captured_by is not None else None,
            "dist": msg.distance_m,
            "evader": msg.evader,
        }
    return msgpack.packb(head | body, use_bin_type=True)


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict = 2, 4, 4, 4
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = 40
UNEXPECTED = "unexpected error while decoding"  # the safety net's prefix (never reached on any input we know)


def _show(v: object) -> str:
    """A short repr of a received value: bounded in length and nesting (a list nested 1,000
    deep, a 1 MB string or a 10,000-digit int never reaches ``repr``)."""
    if isinstance(v, (bytes, bytearray, memoryview)):
        return f"<{len(v)} bytes>"
    if isinstance(v, int) and not isinstance(v, bool) and v.bit_length() > 64:
        return f"<int of {v.bit_length()} bits>"
    try:
        return _REPR.repr(v)
    except Exception:  # a value whose repr fails is shown by its type alone
        return f"<{type(v).__name__}>"


def _is_num(x: object) -> bool:
    t = type(x)
    if t is float or t is int:  # the common case, without the ABC check's cost
        return True
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _num(d: dict[str, Any], key: str) -> float:
    v = d.get(key)
    if not _is_num(v) or not math.isfinite(v):  # type: ignore[arg-type]
        raise MessageError(f"field {key!r} must be a finite number, got {_show(v)}")
    return float(v)  # type: ignore[arg-type]


def _vec(d: dict[str, Any], key: str, n: int, optional: bool = False) -> tuple[float, ...] | None:
    v = d.get(key)
    if v is None and optional:
        return None
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise MessageError(f"field {key!r} must be a list of {n} numbers, got {_show(v)}")
    for x in v:
        if not _is_num(x) or not math.isfinite(x):
            raise MessageError(f"field {key!r} must hold finite numbers, got {_show(x)}")
    return tuple(float(x) for x in v)


def _robot(text: Any, key: str) -> RobotId:
    if not isinstance(text, str):
        raise MessageError(f"field {key!r} must name a robot, got {_show(text)}")
    try:
        rid = RobotId.parse(text)
    except ValueError as e:
        raise MessageError(f"field {key!r}: {_show(text)} is not a robot id") from e
    return _check_robot(rid, key)


def _check_robot(rid: object, key: str) -> RobotId:
    if not isinstance(rid, RobotId) or not isinstance(rid.role, Role):
        raise MessageError(f"field {key!r} must name a robot, got {_show(rid)}")
    if rid.role is Role.OBJECT:
        raise MessageError(f"field {key!r}: {rid} is a tracked object, not a robot")
    if not isinstance(rid.number, int) or not 0 <= rid.number <= MAX_ROBOT_NUMBER:
        raise MessageError(f"field {key!r}: robot number {_show(rid.number)} is out of range")
    return rid


def _bounded(x: object, key: str, low: float, high: float) -> float:
    """``x`` as a float if it is a finite number in [low, high], else MessageError."""
    if not _is_num(x) or not low <= x <= high:  # type: ignore[operator]  # NaN fails both
        raise MessageError(f"field {key!r} must be a number in [{low:g}, {high:g}], got {_show(x)}")
    return float(x)  # type: ignore[arg-type]


def _point(p: object, key: str, bound: float = MAX_POSITION_M) -> None:
    if not isinstance(p, (tuple, list)) or len(p) != 2:
        raise MessageError(f"field {key!r} must be a point (x, y), got {_show(p)}")
    for v in p:
        _bounded(v, key, -bound, bound)


def _pose(p: object, key: str) -> None:
    if not isinstance(p, Pose2):
        raise MessageError(f"field {key!r} must be a pose, got {_show(p)}")
    _point((p.x_m, p.y_m), key)
    _bounded(p.theta_rad, key, -MAX_ANGLE_RAD, MAX_ANGLE_RAD)


def _covariance(c: object, key: str) -> None:
    """A 2x2 position covariance (m^2, row-major): symmetric, positive semi-definite, and no
    variance above :data:`MAX_VARIANCE_M2`."""
    if not isinstance(c, (tuple, list)) or len(c) != 4:
        raise MessageError(f"field {key!r} must hold 4 numbers, got {_show(c)}")
    xx, xy, yx, yy = (_bounded(v, key, -MAX_VARIANCE_M2, MAX_VARIANCE_M2) for v in c)
    if abs(xy - yx) > _SYMMETRY_TOL * max(abs(xx), abs(yy), 1e-12):
        raise MessageError(f"field {key!r} is not symmetric: {xy:g} != {yx:g}")
    if xx < 0.0 or yy < 0.0 or xx * yy - xy * yx < -_SYMMETRY_TOL * max(xx * yy, 1e-12):
        raise MessageError(f"field {key!r} is not positive semi-definite: {_show(c)}")


def _evader_number(n: object) -> None:
    """An evader's number: a small non-negative integer (absent on the wire means 0)."""
    if not isinstance(n, int) or isinstance(n, bool) or not 0 <= n <= MAX_ROBOT_NUMBER:
        raise MessageError(f"field 'evader': an evader number in 0..{MAX_ROBOT_NUMBER}, got {_show(n)}")


def check_plausible(msg: Message) -> Message:
    """``msg`` itself if every field holds a value a robot can send (types, finiteness and the
    bounds of this module); raises :class:`MessageError` otherwise. :func:`decode` applies it
    to every message; receivers may apply it to messages they did not decode."""
    _check_robot(msg.sender, "from")
    _bounded(msg.stamp_s, "t", -MAX_STAMP_S, MAX_STAMP_S)
    if isinstance(msg, RobotState):
        _pose(msg.pose, "pose")
        _bounded(msg.v_mps, "vel", -MAX_SPEED_MPS, MAX_SPEED_MPS)
        _bounded(msg.w_radps, "vel", -MAX_TURN_RADPS, MAX_TURN_RADPS)
        if msg.phase not in _PHASES:
            raise MessageError(f"unknown phase {_show(msg.phase)}")
        if msg.target is not None:
            _point(msg.target, "target")
        if msg.avoiding is not None:
            _check_robot(msg.avoiding, "avoiding")
    elif isinstance(msg, EvaderReport):
        _evader_number(msg.evader)
        _pose(msg.observer, "observer")
        if msg.position is not None:
            _point(msg.position, "pos")
        if msg.covariance is not None:
            _covariance(msg.covariance, "cov")
        _bounded(msg.pan_rad, "cam", -MAX_ANGLE_RAD, MAX_ANGLE_RAD)
        fov = _bounded(msg.fov_rad, "cam", 0.0, 2.0 * math.pi)
        _bounded(msg.range_m, "cam", MIN_SENSOR_RANGE_M, MAX_SENSOR_RANGE_M)
        if fov <= 0.0:
            raise MessageError(f"field 'cam': the field of view must be positive, got {fov:g} rad")
        if msg.bearing_rad is not None:
            _bounded(msg.bearing_rad, "bearing", -MAX_ANGLE_RAD, MAX_ANGLE_RAD)
        _bounded(msg.sigma_bearing_rad, "bearing", 0.0, MAX_SIGMA_BEARING_RAD)
        if msg.velocity_mps is not None:
            _point(msg.velocity_mps, "vel", MAX_SPEED_MPS)
            if math.hypot(*msg.velocity_mps) > MAX_SPEED_MPS:
                raise MessageError(f"field 'vel': speed above {MAX_SPEED_MPS:g} m/s")
    elif isinstance(msg, GameOver):
        _evader_number(msg.evader)
        if msg.reason not in _REASONS:
            raise MessageError(f"unknown game-over reason {_show(msg.reason)}")
        if msg.captured_by is not None:
            _check_robot(msg.captured_by, "by")
        if msg.distance_m is not None:
            _bounded(msg.distance_m, "dist", 0.0, MAX_POSITION_M)
    elif isinstance(msg, FrameLink):
        _check_robot(msg.peer, "peer")
        if msg.peer == msg.sender:
            raise MessageError("field 'peer': a robot links its frame to a teammate's, not its own")
        _point((msg.x_m, msg.y_m), "transform")
        _bounded(msg.theta_rad, "transform", -MAX_ANGLE_RAD, MAX_ANGLE_RAD)
        _bounded(msg.score, "score", 0.0, 1.0)
        if msg.source not in _LINK_SOURCES:
            raise MessageError(f"unknown frame link source {_show(msg.source)}")
    elif isinstance(msg, MapUpdate):
        _bounded(msg.resolution_m, "res", MIN_MAP_RESOLUTION_M, MAX_MAP_RESOLUTION_M)
        _point((msg.origin_x_m, msg.origin_y_m), "origin")
        a = msg.logodds
        ok = isinstance(a, np.ndarray) and a.dtype == np.int8 and a.ndim == 2 and 0 < a.size <= MAX_MAP_CELLS
        if not ok:
            raise MessageError(f"map cells must be a 2-D int8 array of 1 to {MAX_MAP_CELLS} cells")
    else:
        raise MessageError(f"not a message: {type(msg).__name__}")
    return msg


def decode(payload: bytes, game: str) -> Message:
    """Parse and validate one message for ``game``; raises :class:`MessageError` and nothing
    else, whatever the bytes (an unforeseen failure of the validator is wrapped too, with
    the prefix :data:`UNEXPECTED`)."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message of {len(payload)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise MessageError(f"not msgpack: {_show(str(e))}") from e
    try:
        return check_plausible(_parse(d, game))
    except MessageError:
        raise
    except Exception as e:  # the safety net: no input may escape as another error
        raise MessageError(f"{UNEXPECTED}: {type(e).__name__}: {_show(str(e))}") from e


def _parse(d: object, game: str) -> Message:
    """The message an unpacked msgpack object holds (types checked, not yet plausibility)."""
    if not isinstance(d, dict):
        raise MessageError("message must be a map")
    if d.get("v") != PROTOCOL_VERSION:
        raise MessageError(f"unsupported protocol version {_show(d.get('v'))}")
    if d.get("game") != game:
        raise MessageError(f"message for game {_show(d.get('game'))}, not {game!r}")
    sender = _robot(d.get("from"), "from")
    t = _num(d, "t")
    kind = d.get("type")
    frame: RobotId | None = None
    if kind in ("state", "evader", "map"):
        text = d.get("frame", "team")
        if text != "team" and text != str(sender):
            raise MessageError(f"positions must be in the team frame or the sender's own, got {_show(text)}")
        frame = None if text == "team" else sender
    if kind == "state":
        x, y, th = _vec(d, "pose", 3)  # type: ignore[misc]
        v, w = _vec(d, "vel", 2)  # type: ignore[misc]
        phase = d.get("phase")
        if phase not in _PHASES:
            raise MessageError(f"unknown phase {_show(phase)}")
        target = _vec(d, "target", 2, optional=True)
        avoiding = d.get("avoiding")
        avoided = _robot(avoiding, "avoiding") if avoiding is not None else None
        return RobotState(sender, t, Pose2(x, y, th), v, w, phase, target, avoided, frame)  # type: ignore[arg-type]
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
        return EvaderReport(
            sender, t, Pose2(ox, oy, oth), pos, cov, pan, fov, rng, b, sb, vel, frame,  # type: ignore[arg-type]
            d.get("evader", 0),
        )
    if kind == "game_over":
        reason = d.get("reason")
        if reason not in _REASONS:
            raise MessageError(f"unknown game-over reason {_show(reason)}")
        by = d.get("by")
        dist = d.get("dist")
        return GameOver(
            sender,
            t,
            reason,
            _robot(by, "by") if by is not None else None,
            _num(d, "dist") if dist is not None else None,
            d.get("evader", 0),
        )
    if kind == "map":
        return replace(_decode_map(d, sender, t), frame=frame)
    if kind == "frame_link":
        tx, ty, tth = _vec(d, "transform", 3)  # type: ignore[misc]
        source = d.get("source")
        if source not in _LINK_SOURCES:
            raise MessageError(f"unknown frame link source {_show(source)}")
        return FrameLink(sender, t, _robot(d.get("peer"), "peer"), tx, ty, tth, _num(d, "score"), source)
    raise MessageError(f"unknown message type {_show(kind)}")


def _decode_map(d: dict[str, Any], sender: RobotId, t: float) -> MapUpdate:
    res = _num(d, "res")
    if not MIN_MAP_RESOLUTION_M <= res <= MAX_MAP_RESOLUTION_M:
        raise MessageError(f"map resolution {res} m is out of range")
    ox, oy = _vec(d, "origin", 2)  # type: ignore[misc]
    if max(abs(ox), abs(oy)) > MAX_POSITION_M:  # before the cells are inflated
        raise MessageError(f"map origin ({ox:g}, {oy:g}) m is beyond {MAX_POSITION_M:g} m")
    size = d.get("size")
    if (
        not isinstance(size, list)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
        or size[0] * size[1] > MAX_MAP_CELLS
    ):
        raise MessageError(f"field 'size' must be [width, height] within {MAX_MAP_CELLS} cells, "
                           f"got {_show(size)}")
    w, h = size
    packed = d.get("cells")
    if not isinstance(packed, bytes):
        raise MessageError("field 'cells' must be zlib-compressed bytes")
    try:
        z = zlib.decompressobj()
        raw = z.decompress(packed, w * h + 1)  # bounded: never inflates more than the map
    except zlib.error as e:
        raise MessageError(f"map cells: {_show(str(e))}") from e
    if len(raw) != w * h or not z.eof:
        raise MessageError(f"map cells hold {len(raw)} bytes, expected {w * h}")
    cells = np.frombuffer(raw, dtype=np.int8).reshape(h, w)
    return MapUpdate(sender, t, res, ox, oy, cells)
