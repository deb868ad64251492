"""PTZ units: one camera model's messages and replies in agent units, over its wire codec.

:class:`PtzUnit` is the one base for every model: it converts between the agent's convention
and the camera's, builds the start-up, move, zoom and shutdown sequences, and turns the reply
stream into controller events (:meth:`PtzUnit.feed`). A model (:class:`ViscaPtz` for the Sony
EVI-D30/D70, :class:`Vcc4Ptz` for the Canon VC-C4) supplies only its limits, its messages and
how one of its replies reads (an :class:`Answer`, in camera units).

Sign convention: the agent uses pan CCW-positive (to the robot's left) and tilt up-positive, in
radians; both cameras turn to their right for positive pan. The sign flip happens only in
:func:`robot_pan_to_camera_deg` / :func:`camera_pan_deg_to_robot` (and the tilt flip of an
upside-down mount in :func:`robot_tilt_to_camera_deg` and :meth:`PtzUnit.feed`).

:class:`PtzPose` and :func:`slew_toward` are shared with the simulated camera, which moves
like the real pedestal.
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import ClassVar

from agent.wire import vcc4, visca
from agent.wire.vcc4 import (
    VCC4_HFOV_WIDE_DEG,
    VCC4_PAN_LIMITS_DEG,
    VCC4_TILT_LIMITS_DEG,
    VCC4_ZOOM_MAX,
    VCC4_ZOOM_RATIO,
)
from agent.wire.visca import EVI_D30, ViscaError, ViscaModel, ViscaReplyKind

log = logging.getLogger(__name__)

VISCA_MAX_REPLY = 16
"""Longest VISCA packet (bytes, header and terminator included)."""
VCC4_MAX_REPLY = 14
"""Longest VC-C4 answer (bytes, ``FE`` to ``EF``)."""


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


# --------------------------------------------------------------------------------------------
# Agent-frame conversions
# --------------------------------------------------------------------------------------------


def robot_pan_to_camera_deg(pan_rad: float, inverted: bool = False) -> float:
    """Agent pan (rad, CCW-positive) → camera pan (deg, positive to the camera's right)."""
    deg = -math.degrees(pan_rad)
    return -deg if inverted else deg


def camera_pan_deg_to_robot(pan_deg: float, inverted: bool = False) -> float:
    """Camera pan (deg, positive right) → agent pan (rad, CCW-positive)."""
    rad = -math.radians(pan_deg)
    return -rad if inverted else rad


def robot_tilt_to_camera_deg(tilt_rad: float, inverted: bool = False) -> float:
    """Agent tilt (rad, up-positive) → camera tilt (deg); an upside-down mount flips it."""
    deg = math.degrees(tilt_rad)
    return -deg if inverted else deg


def split_resync(
    buffer: bytes,
    end_byte: int,
    starts: Callable[[int], bool],
    valid: Callable[[bytes], bool],
    max_len: int,
) -> tuple[list[bytes], bytes]:
    """Cut a reply stream into packets ending in ``end_byte``, resynchronising after garbage.

    A packet is taken from the last byte that ``starts`` one and makes a packet ``valid``
    (only the last ``max_len`` bytes before a terminator are tried, so noise stays linear), so
    garbage before a reply (a stray byte, the head of a cut reply) does not swallow the reply.
    When nothing there is valid the packet from the first start byte (or the bytes before the
    terminator) is still returned, for the caller to log as malformed. The unfinished rest
    keeps at most ``max_len - 1`` bytes, from its first start byte. Returns (packets, rest).
    """
    packets: list[bytes] = []
    pos = 0
    while (end := buffer.find(bytes((end_byte,)), pos)) >= 0:
        lo = max(pos, end + 1 - max_len)
        candidates = [k for k in range(lo, end) if starts(buffer[k])]
        pick = next((k for k in reversed(candidates) if valid(buffer[k : end + 1])), None)
        if pick is None:
            pick = candidates[0] if candidates else lo
        packets.append(bytes(buffer[pick : end + 1]))
        pos = end + 1
    lo = max(pos, len(buffer) - max_len + 1)
    first = next((k for k in range(lo, len(buffer)) if starts(buffer[k])), len(buffer))
    return packets, bytes(buffer[first:])


@dataclass(frozen=True, slots=True)
class PtzPose:
    """Where the camera points: pan CCW-positive and tilt up-positive (rad), zoom in [0, 1]."""

    pan_rad: float = 0.0
    tilt_rad: float = 0.0
    zoom: float = 0.0


def slew_toward(current: float, target: float, max_rate: float, dt_s: float) -> float:
    """Move ``current`` toward ``target`` by at most ``max_rate * dt_s`` (same units)."""
    step = max_rate * max(dt_s, 0.0)
    d = target - current
    return target if abs(d) <= step else current + math.copysign(step, d)


# --------------------------------------------------------------------------------------------
# The unit base
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Outgoing:
    """One camera message and how many reply bytes to ask P2OS for (0: none expected)."""

    data: bytes
    reply_bytes: int = 0


class AnswerKind(Enum):
    """What one valid camera reply means to the controller."""

    ACK = "ack"  # any other valid answer (it proves the line is bidirectional)
    BUSY = "busy"  # the last message must be sent again
    ERROR = "error"  # the camera refused the command (``code``)
    CANCELLED = "cancelled"  # a command was cancelled: nothing to report
    PAN_TILT = "pan_tilt"  # the position (``pan_deg``, ``tilt_deg``)
    ZOOM = "zoom"  # the zoom position (``zoom_units``)


@dataclass(frozen=True, slots=True)
class Answer:
    """One camera reply in the camera's units (degrees, positive right/up; raw zoom)."""

    kind: AnswerKind
    pan_deg: float = 0.0
    tilt_deg: float = 0.0
    zoom_units: int = 0
    code: int = 0


class PtzUnit(ABC):
    """The model-independent part of a PTZ unit; a model fills in the abstract members.

    Not thread-safe: one thread (the controller's) calls :meth:`feed`.
    """

    protocol: ClassVar[str]
    """Protocol name for log messages."""

    def __init__(self, inverted: bool = False) -> None:
        self.inverted = inverted
        self._rx = b""

    # --- model facts ---------------------------------------------------------------------

    @property
    @abstractmethod
    def pan_limits_deg(self) -> tuple[float, float]:
        """Camera pan range (degrees, positive right)."""

    @property
    @abstractmethod
    def tilt_limits_deg(self) -> tuple[float, float]:
        """Camera tilt range (degrees, positive up, as mounted upright)."""

    @property
    @abstractmethod
    def zoom_max(self) -> int:
        """Zoom position at full tele (0 is wide)."""

    @property
    @abstractmethod
    def hfov_wide_deg(self) -> float:
        """Horizontal field of view at zoom 0."""

    @property
    @abstractmethod
    def zoom_ratio(self) -> float:
        """Optical zoom ratio (focal length at tele over wide)."""

    @property
    @abstractmethod
    def max_rates_radps(self) -> tuple[float, float]:
        """Pan and tilt slew rates used for pose prediction."""

    # --- model messages and replies ------------------------------------------------------

    @abstractmethod
    def wake(self) -> list[Outgoing]:
        """Messages that power the camera on and prepare it for motion commands."""

    @abstractmethod
    def pan_tilt_deg(self, pan_deg: float, tilt_deg: float) -> Outgoing:
        """Absolute move in camera degrees."""

    @abstractmethod
    def zoom_units(self, units: int) -> Outgoing:
        """Absolute zoom in camera units (0 … :attr:`zoom_max`)."""

    @abstractmethod
    def power_off(self) -> Outgoing: ...

    @abstractmethod
    def stop(self) -> list[Outgoing]: ...

    @abstractmethod
    def inquire(self) -> list[Outgoing]:
        """Messages that ask for the pan/tilt and zoom positions."""

    @abstractmethod
    def split(self, buffer: bytes) -> tuple[list[bytes], bytes]:
        """Cut the reply stream into packets; returns (packets, unfinished rest)."""

    @abstractmethod
    def answer(self, packet: bytes) -> Answer | None:
        """What one reply packet says; None if it is malformed."""

    # --- shared ----------------------------------------------------------------------------

    @property
    def pan_limits_rad(self) -> tuple[float, float]:
        lo, hi = self.pan_limits_deg
        return math.radians(lo), math.radians(hi)

    @property
    def tilt_limits_rad(self) -> tuple[float, float]:
        lo, hi = self.tilt_limits_deg
        if self.inverted:
            return math.radians(-hi), math.radians(-lo)
        return math.radians(lo), math.radians(hi)

    @property
    def hfov_wide_rad(self) -> float:
        return math.radians(self.hfov_wide_deg)

    def startup(self) -> list[Outgoing]:
        """Wake the camera, centre it and zoom out."""
        return [*self.wake(), *self.pan_tilt(PtzPose()), *self.zoom(0.0)]

    def pan_tilt(self, pose: PtzPose) -> list[Outgoing]:
        """Messages that move pan and tilt to ``pose``."""
        pan = robot_pan_to_camera_deg(pose.pan_rad, self.inverted)
        tilt = robot_tilt_to_camera_deg(pose.tilt_rad, self.inverted)
        return [self.pan_tilt_deg(pan, tilt)]

    def zoom(self, zoom: float) -> list[Outgoing]:
        """Messages that set zoom (0 wide … 1 tele)."""
        return [self.zoom_units(round(_clamp(zoom, 0.0, 1.0) * self.zoom_max))]

    def shutdown(self) -> list[Outgoing]:
        """Centre, zoom out and power off."""
        return [*self.pan_tilt(PtzPose()), *self.zoom(0.0), self.power_off()]

    def feed(self, data: bytes) -> list[tuple[str, float]]:
        """Decode reply bytes into ``("pan"|"tilt"|"zoom"|"error"|"busy"|"ack", value)`` events.

        Angles in rad (agent convention), zoom in [0, 1], errors as the camera's code; "busy"
        means the last message must be sent again; "ack" is any other valid answer (it proves
        the line is bidirectional). A reply split across calls is reassembled.
        """
        packets, self._rx = self.split(self._rx + data)
        events: list[tuple[str, float]] = []
        for packet in packets:
            a = self.answer(packet)
            if a is None:
                log.debug("ignoring malformed %s reply %s", self.protocol, packet.hex())
                continue
            if a.kind is AnswerKind.PAN_TILT:
                sign = -1.0 if self.inverted else 1.0
                events.append(("pan", camera_pan_deg_to_robot(a.pan_deg, self.inverted)))
                events.append(("tilt", sign * math.radians(a.tilt_deg)))
            elif a.kind is AnswerKind.ZOOM:
                events.append(("zoom", _clamp(a.zoom_units / self.zoom_max, 0.0, 1.0)))
            elif a.kind is AnswerKind.ERROR:
                events.append(("error", float(a.code)))
            elif a.kind is not AnswerKind.CANCELLED:
                events.append((a.kind.value, 0.0))
        return events


# --------------------------------------------------------------------------------------------
# The models
# --------------------------------------------------------------------------------------------


class ViscaPtz(PtzUnit):
    """Sony EVI-D30/D70 over VISCA."""

    protocol = "VISCA"

    def __init__(
        self,
        model: ViscaModel = EVI_D30,
        address: int = 1,
        pan_speed: int | None = None,
        tilt_speed: int | None = None,
        inverted: bool = False,
    ) -> None:
        super().__init__(inverted)
        self.model = model
        self.address = address
        self.pan_speed = pan_speed or model.pan_speed_max
        self.tilt_speed = tilt_speed or model.tilt_speed_max

    @property
    def pan_limits_deg(self) -> tuple[float, float]:
        return self.model.pan_limits_deg

    @property
    def tilt_limits_deg(self) -> tuple[float, float]:
        return self.model.tilt_limits_deg

    @property
    def zoom_max(self) -> int:
        return self.model.zoom_max

    @property
    def hfov_wide_deg(self) -> float:
        return self.model.hfov_wide_deg

    @property
    def zoom_ratio(self) -> float:
        return self.model.zoom_ratio

    @property
    def max_rates_radps(self) -> tuple[float, float]:
        return math.radians(3.33 * self.pan_speed), math.radians(2.5 * self.tilt_speed)

    def wake(self) -> list[Outgoing]:
        return [
            Outgoing(visca.visca_if_clear() + visca.visca_address_set(), 9),
            Outgoing(visca.visca_power(True, self.address), 6),
        ]

    def pan_tilt_deg(self, pan_deg: float, tilt_deg: float) -> Outgoing:
        m = self.model
        pan = visca.visca_pan_deg_to_units(pan_deg, m)
        tilt = visca.visca_tilt_deg_to_units(tilt_deg, m)
        msg = visca.pan_tilt_absolute(pan, tilt, self.pan_speed, self.tilt_speed, self.address, m)
        return Outgoing(msg, 3)

    def zoom_units(self, units: int) -> Outgoing:
        return Outgoing(visca.zoom_direct(units, self.address, self.model.zoom_max), 3)

    def power_off(self) -> Outgoing:
        return Outgoing(visca.visca_power(False, self.address), 6)

    def stop(self) -> list[Outgoing]:
        msg = visca.pan_tilt_stop(self.pan_speed, self.tilt_speed, self.address, self.model)
        return [Outgoing(msg, 3)]

    def inquire(self) -> list[Outgoing]:
        return [
            Outgoing(visca.pan_tilt_inquiry(self.address), 11),
            Outgoing(visca.zoom_inquiry(self.address), 7),
        ]

    def split(self, buffer: bytes) -> tuple[list[bytes], bytes]:
        """``FF``-terminated replies, each from its header byte (bit 7 set) on."""
        return split_resync(
            buffer,
            visca.VISCA_TERMINATOR,
            lambda b: b & 0x80 != 0,
            lambda p: visca.parse_visca_reply(p) is not None,
            VISCA_MAX_REPLY,
        )

    def answer(self, packet: bytes) -> Answer | None:
        reply = visca.parse_visca_reply(packet)
        if reply is None:
            return None
        if reply.kind is ViscaReplyKind.ERROR:
            if reply.error == ViscaError.BUFFER_FULL:
                return Answer(AnswerKind.BUSY)
            if reply.error == ViscaError.CANCELLED:
                return Answer(AnswerKind.CANCELLED)
            return Answer(AnswerKind.ERROR, code=reply.error or 0)
        pt = visca.decode_pan_tilt_position(reply)
        if pt is not None:
            pan_deg = visca.visca_pan_units_to_deg(pt[0], self.model)
            tilt_deg = visca.visca_tilt_units_to_deg(pt[1], self.model)
            return Answer(AnswerKind.PAN_TILT, pan_deg=pan_deg, tilt_deg=tilt_deg)
        zoom = visca.decode_zoom_position(reply)
        if zoom is not None:
            return Answer(AnswerKind.ZOOM, zoom_units=zoom)
        return Answer(AnswerKind.ACK)


class Vcc4Ptz(PtzUnit):
    """Canon VC-C4."""

    protocol = "VC-C4"

    def __init__(
        self,
        camera: int = 0,
        pan_slew_degps: float = 90.0,
        tilt_slew_degps: float = 69.0,
        inverted: bool = False,
    ) -> None:
        super().__init__(inverted)
        self.camera = camera
        self.pan_slew_degps = pan_slew_degps
        self.tilt_slew_degps = tilt_slew_degps

    @property
    def pan_limits_deg(self) -> tuple[float, float]:
        return VCC4_PAN_LIMITS_DEG

    @property
    def tilt_limits_deg(self) -> tuple[float, float]:
        return VCC4_TILT_LIMITS_DEG

    @property
    def zoom_max(self) -> int:
        return VCC4_ZOOM_MAX

    @property
    def hfov_wide_deg(self) -> float:
        return VCC4_HFOV_WIDE_DEG

    @property
    def zoom_ratio(self) -> float:
        return VCC4_ZOOM_RATIO

    @property
    def max_rates_radps(self) -> tuple[float, float]:
        return math.radians(self.pan_slew_degps), math.radians(self.tilt_slew_degps)

    def wake(self) -> list[Outgoing]:
        c = self.camera
        return [
            Outgoing(vcc4.vcc4_power(True, c), 6),
            Outgoing(vcc4.vcc4_host_control(c), 6),
            Outgoing(vcc4.vcc4_init(c), 6),
            Outgoing(vcc4.vcc4_set_tilt_range(*VCC4_TILT_LIMITS_DEG, camera=c), 6),
            Outgoing(vcc4.vcc4_pan_slew(self.pan_slew_degps, c), 6),
            Outgoing(vcc4.vcc4_tilt_slew(self.tilt_slew_degps, c), 6),
        ]

    def pan_tilt_deg(self, pan_deg: float, tilt_deg: float) -> Outgoing:
        return Outgoing(vcc4.vcc4_pan_tilt(pan_deg, tilt_deg, self.camera), 6)

    def zoom_units(self, units: int) -> Outgoing:
        return Outgoing(vcc4.vcc4_zoom(units, self.camera), 6)

    def power_off(self) -> Outgoing:
        return Outgoing(vcc4.vcc4_power(False, self.camera), 6)

    def stop(self) -> list[Outgoing]:
        return [Outgoing(vcc4.vcc4_stop(self.camera), 6)]

    def inquire(self) -> list[Outgoing]:
        return [
            Outgoing(vcc4.vcc4_pan_tilt_request(self.camera), 14),
            Outgoing(vcc4.vcc4_zoom_request(self.camera), 10),
        ]

    def split(self, buffer: bytes) -> tuple[list[bytes], bytes]:
        """``FE … EF`` answers, each from its ``FE`` on."""
        return split_resync(
            buffer, 0xEF, lambda b: b == 0xFE, lambda p: vcc4.parse_vcc4_reply(p) is not None, VCC4_MAX_REPLY
        )

    def answer(self, packet: bytes) -> Answer | None:
        reply = vcc4.parse_vcc4_reply(packet)
        if reply is None:
            return None
        if reply.busy:
            return Answer(AnswerKind.BUSY)
        if not reply.ok:
            return Answer(AnswerKind.ERROR, code=reply.e0)
        pt = vcc4.decode_vcc4_pan_tilt(reply)
        if pt is not None:
            return Answer(AnswerKind.PAN_TILT, pan_deg=pt[0], tilt_deg=pt[1])
        zoom = vcc4.decode_vcc4_zoom(reply)
        if zoom is not None:
            return Answer(AnswerKind.ZOOM, zoom_units=zoom)
        return Answer(AnswerKind.ACK)
