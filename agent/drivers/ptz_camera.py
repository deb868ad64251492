"""PTZ camera driver: Sony EVI-D30/D70 (VISCA) and Canon VC-C4 control, frames, detection.

Layers, each usable alone:
  * pure codecs (``visca_*``/``pan_tilt_*``/``zoom_*`` for VISCA, ``vcc4_*`` for the Canon) that
    turn one command into the exact bytes the camera expects, and reply parsers that never raise;
  * unit conversions between degrees and each model's position units, clamped to its limits;
  * :class:`ControlLine` — the camera's serial line, either a host port
    (:class:`SerialControlLine`) or the robot's P2OS AUX port (:class:`AuxControlLine`);
  * :class:`PtzController` — paces commands (cameras are slow: one every 0.3 s), tracks the pose
    the camera reports, or predicts it from slew rates when the line is unidirectional;
  * pure aiming functions (:func:`aim_pan`) that keep the evader centred or sweep when searching;
  * :class:`FrameSource` (OpenCV ``VideoCapture``) and :class:`PtzCameraDriver`, the
    :class:`~agent.ports.CameraDriver` for a real robot.

Sign convention: the agent uses pan CCW-positive (to the robot's left) and tilt up-positive, in
radians; both cameras turn to their right for positive pan. The sign flip happens only in
:func:`robot_pan_to_camera_deg` / :func:`camera_pan_deg_to_robot`.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from agent.estimation.marker_detection import CameraModel, MarkerConfig, MarkerDetector
from agent.ports import DeviceNotFound, DriverError, PermissionDeniedOnPort
from agent.types import DetectionSet, LaserScan, wrap_angle

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# VISCA (Sony EVI-D30 / EVI-D70)
# --------------------------------------------------------------------------------------------

VISCA_TERMINATOR = 0xFF
VISCA_BROADCAST = 0x88


@dataclass(frozen=True, slots=True)
class ViscaModel:
    """Position scales (units per degree) and limits (degrees, raw units) of one VISCA camera."""

    name: str
    pan_units_per_deg: float
    tilt_units_per_deg: float
    pan_min_units: int
    pan_max_units: int
    tilt_min_units: int
    tilt_max_units: int
    zoom_max: int
    pan_speed_max: int
    tilt_speed_max: int
    hfov_wide_deg: float
    zoom_ratio: float

    @property
    def pan_limits_deg(self) -> tuple[float, float]:
        return (
            self.pan_min_units / self.pan_units_per_deg,
            self.pan_max_units / self.pan_units_per_deg,
        )

    @property
    def tilt_limits_deg(self) -> tuple[float, float]:
        return (
            self.tilt_min_units / self.tilt_units_per_deg,
            self.tilt_max_units / self.tilt_units_per_deg,
        )


#: EVI-D30/D31: ±100° pan at 8.8 units/deg, ±25° tilt at 12 units/deg (Sony manual, Player).
EVI_D30 = ViscaModel(
    name="EVI-D30",
    pan_units_per_deg=8.8,
    tilt_units_per_deg=12.0,
    pan_min_units=-880,
    pan_max_units=880,
    tilt_min_units=-300,
    tilt_max_units=300,
    zoom_max=0x03FF,
    pan_speed_max=0x18,
    tilt_speed_max=0x14,
    hfov_wide_deg=48.8,
    zoom_ratio=12.0,
)

#: EVI-D70 native mode: ±170° pan, −30…+90° tilt, 40/3 units/deg on both axes (Sony manual).
EVI_D70 = ViscaModel(
    name="EVI-D70",
    pan_units_per_deg=40.0 / 3.0,
    tilt_units_per_deg=40.0 / 3.0,
    pan_min_units=-0x08DB,
    pan_max_units=0x08DB,
    tilt_min_units=-400,
    tilt_max_units=0x04B0,
    zoom_max=0x4000,
    pan_speed_max=0x18,
    tilt_speed_max=0x14,
    hfov_wide_deg=48.0,
    zoom_ratio=18.0,
)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def visca_pan_deg_to_units(deg: float, model: ViscaModel = EVI_D30) -> int:
    """Camera pan angle (degrees, positive to the camera's right) → clamped position units."""
    u = round(deg * model.pan_units_per_deg)
    return int(_clamp(u, model.pan_min_units, model.pan_max_units))


def visca_tilt_deg_to_units(deg: float, model: ViscaModel = EVI_D30) -> int:
    """Tilt angle (degrees, positive up) → clamped position units."""
    u = round(deg * model.tilt_units_per_deg)
    return int(_clamp(u, model.tilt_min_units, model.tilt_max_units))


def visca_pan_units_to_deg(units: int, model: ViscaModel = EVI_D30) -> float:
    """Pan position units → degrees (positive to the camera's right)."""
    return units / model.pan_units_per_deg


def visca_tilt_units_to_deg(units: int, model: ViscaModel = EVI_D30) -> float:
    """Tilt position units → degrees (positive up)."""
    return units / model.tilt_units_per_deg


def visca_nibbles(value: int) -> bytes:
    """A 16-bit two's complement value as four ``0p 0q 0r 0s`` bytes, most significant first."""
    v = value & 0xFFFF
    return bytes(((v >> 12) & 0xF, (v >> 8) & 0xF, (v >> 4) & 0xF, v & 0xF))


def visca_from_nibbles(data: bytes, signed: bool = True) -> int:
    """Inverse of :func:`visca_nibbles`; keeps only the low nibble of each byte (as libvisca)."""
    v = 0
    for b in data[:4]:
        v = (v << 4) | (b & 0xF)
    if signed and v >= 0x8000:
        v -= 0x10000
    return v


def _visca(address: int, *body: int) -> bytes:
    if not 1 <= address <= 7:
        raise ValueError(f"VISCA camera address must be 1..7, got {address}")
    return bytes((0x80 | address, *body, VISCA_TERMINATOR))


def _check_speed(speed: int, maximum: int, what: str) -> int:
    if not 1 <= speed <= maximum:
        raise ValueError(f"VISCA {what} speed must be 1..{maximum:#04x}, got {speed}")
    return speed


def visca_address_set() -> bytes:
    """Broadcast AddressSet: the first camera takes address 1 (reply ``88 30 0n FF``)."""
    return bytes((VISCA_BROADCAST, 0x30, 0x01, VISCA_TERMINATOR))


def visca_if_clear() -> bytes:
    """Broadcast IF_Clear: empties the cameras' command buffers."""
    return bytes((VISCA_BROADCAST, 0x01, 0x00, 0x01, VISCA_TERMINATOR))


def visca_power(on: bool, address: int = 1) -> bytes:
    """CAM_Power on or off."""
    return _visca(address, 0x01, 0x04, 0x00, 0x02 if on else 0x03)


def visca_power_inquiry(address: int = 1) -> bytes:
    """CAM_PowerInq; answered ``y0 50 02 FF`` (on) or ``y0 50 03 FF`` (standby)."""
    return _visca(address, 0x09, 0x04, 0x00)


def zoom_direct(position: int, address: int = 1, zoom_max: int = EVI_D30.zoom_max) -> bytes:
    """CAM_Zoom Direct to ``position`` (0 wide … ``zoom_max`` tele), clamped."""
    return _visca(address, 0x01, 0x04, 0x47, *visca_nibbles(int(_clamp(position, 0, zoom_max))))


def zoom_inquiry(address: int = 1) -> bytes:
    """CAM_ZoomPosInq; answered ``y0 50 0p 0q 0r 0s FF``."""
    return _visca(address, 0x09, 0x04, 0x47)


class PanDir(int, Enum):
    """Pan-tilt drive pan byte."""

    LEFT = 0x01
    RIGHT = 0x02
    STOP = 0x03


class TiltDir(int, Enum):
    """Pan-tilt drive tilt byte."""

    UP = 0x01
    DOWN = 0x02
    STOP = 0x03


def pan_tilt_drive(
    pan: PanDir,
    tilt: TiltDir,
    pan_speed: int,
    tilt_speed: int,
    address: int = 1,
    model: ViscaModel = EVI_D30,
) -> bytes:
    """Pan-tiltDrive at the given speeds (1…model maximum) in the given directions."""
    return _visca(
        address,
        0x01,
        0x06,
        0x01,
        _check_speed(pan_speed, model.pan_speed_max, "pan"),
        _check_speed(tilt_speed, model.tilt_speed_max, "tilt"),
        int(pan),
        int(tilt),
    )


def pan_tilt_stop(
    pan_speed: int = 0x10, tilt_speed: int = 0x0A, address: int = 1, model: ViscaModel = EVI_D30
) -> bytes:
    """Stop pan and tilt (a drive with both directions ``03``; the speeds must still be valid)."""
    return pan_tilt_drive(PanDir.STOP, TiltDir.STOP, pan_speed, tilt_speed, address, model)


def _pan_tilt_position(
    mode: int,
    pan_units: int,
    tilt_units: int,
    pan_speed: int,
    tilt_speed: int,
    address: int,
    model: ViscaModel,
) -> bytes:
    return _visca(
        address,
        0x01,
        0x06,
        mode,
        _check_speed(pan_speed, model.pan_speed_max, "pan"),
        _check_speed(tilt_speed, model.tilt_speed_max, "tilt"),
        *visca_nibbles(pan_units),
        *visca_nibbles(tilt_units),
    )


def pan_tilt_absolute(
    pan_units: int,
    tilt_units: int,
    pan_speed: int,
    tilt_speed: int,
    address: int = 1,
    model: ViscaModel = EVI_D30,
) -> bytes:
    """Pan-tiltDrive AbsolutePosition; positions in camera units (clamped to the model)."""
    pan = int(_clamp(pan_units, model.pan_min_units, model.pan_max_units))
    tilt = int(_clamp(tilt_units, model.tilt_min_units, model.tilt_max_units))
    return _pan_tilt_position(0x02, pan, tilt, pan_speed, tilt_speed, address, model)


def pan_tilt_relative(
    pan_units: int,
    tilt_units: int,
    pan_speed: int,
    tilt_speed: int,
    address: int = 1,
    model: ViscaModel = EVI_D30,
) -> bytes:
    """Pan-tiltDrive RelativePosition: move by the given units (16-bit two's complement)."""
    if not (-0x8000 <= pan_units <= 0x7FFF and -0x8000 <= tilt_units <= 0x7FFF):
        raise ValueError("VISCA relative move must fit in 16 signed bits")
    return _pan_tilt_position(0x03, pan_units, tilt_units, pan_speed, tilt_speed, address, model)


def pan_tilt_home(address: int = 1) -> bytes:
    """Pan-tiltDrive Home (centre)."""
    return _visca(address, 0x01, 0x06, 0x04)


def pan_tilt_reset(address: int = 1) -> bytes:
    """Pan-tiltDrive Reset (re-initialise the pedestal)."""
    return _visca(address, 0x01, 0x06, 0x05)


def pan_tilt_inquiry(address: int = 1) -> bytes:
    """Pan-tiltPosInq; answered ``y0 50 0w 0w 0w 0w 0z 0z 0z 0z FF``."""
    return _visca(address, 0x09, 0x06, 0x12)


def visca_version_inquiry(address: int = 1) -> bytes:
    """CAM_VersionInq; answered with vendor, model, ROM version and socket count."""
    return _visca(address, 0x09, 0x00, 0x02)


def visca_cancel(socket: int, address: int = 1) -> bytes:
    """Cancel the command in socket 1 or 2 (answered with error ``6y 04``)."""
    if socket not in (1, 2):
        raise ValueError(f"VISCA socket must be 1 or 2, got {socket}")
    return bytes((0x80 | address, 0x20 | socket, VISCA_TERMINATOR))


class ViscaReplyKind(StrEnum):
    """What a camera → host VISCA packet says."""

    ACK = "ack"
    COMPLETION = "completion"
    ERROR = "error"
    ADDRESS = "address"
    IF_CLEAR = "if_clear"


class ViscaError(int, Enum):
    """Error codes in ``6y ee`` replies."""

    MESSAGE_LENGTH = 0x01
    SYNTAX = 0x02
    BUFFER_FULL = 0x03
    CANCELLED = 0x04
    NO_SOCKET = 0x05
    NOT_EXECUTABLE = 0x41


@dataclass(frozen=True, slots=True)
class ViscaReply:
    """One decoded VISCA reply; ``payload`` is the bytes between the type byte and ``FF``."""

    kind: ViscaReplyKind
    sender: int
    socket: int
    payload: bytes = b""
    error: int | None = None

    @property
    def error_name(self) -> str | None:
        """Readable error name, or the hex code for codes outside the table."""
        if self.error is None:
            return None
        try:
            return ViscaError(self.error).name
        except ValueError:
            return f"0x{self.error:02x}"


def parse_visca_reply(packet: bytes) -> ViscaReply | None:
    """Decode one packet ending in ``FF``; None for anything that is not a valid reply."""
    if len(packet) < 3 or packet[-1] != VISCA_TERMINATOR or not packet[0] & 0x80:
        return None
    head, kind_byte, body = packet[0], packet[1], bytes(packet[2:-1])
    if head == VISCA_BROADCAST:
        if kind_byte == 0x30 and len(body) == 1:
            return ViscaReply(ViscaReplyKind.ADDRESS, 0, 0, body)
        if kind_byte == 0x01 and body == b"\x00\x01":
            return ViscaReply(ViscaReplyKind.IF_CLEAR, 0, 0)
        return None
    if head & 0x0F:
        return None
    sender = (head >> 4) & 0x07
    nib, socket = kind_byte >> 4, kind_byte & 0x0F
    if nib == 0x4 and not body:
        return ViscaReply(ViscaReplyKind.ACK, sender, socket)
    if nib == 0x5:
        return ViscaReply(ViscaReplyKind.COMPLETION, sender, socket, body)
    if nib == 0x6 and len(body) == 1:
        return ViscaReply(ViscaReplyKind.ERROR, sender, socket, body, error=body[0])
    return None


def split_visca_stream(buffer: bytes) -> tuple[list[bytes], bytes]:
    """Cut a byte stream into ``FF``-terminated packets; returns (packets, unfinished rest)."""
    packets: list[bytes] = []
    start = 0
    for i, b in enumerate(buffer):
        if b == VISCA_TERMINATOR:
            packets.append(bytes(buffer[start : i + 1]))
            start = i + 1
    rest = bytes(buffer[start:])
    if len(rest) > 16:  # longer than any VISCA packet: line noise, resynchronise
        rest = b""
    return packets, rest


def decode_pan_tilt_position(reply: ViscaReply) -> tuple[int, int] | None:
    """(pan_units, tilt_units) from a Pan-tiltPosInq answer, None if it is not one."""
    if reply.kind is not ViscaReplyKind.COMPLETION or reply.socket != 0 or len(reply.payload) != 8:
        return None
    return visca_from_nibbles(reply.payload[:4]), visca_from_nibbles(reply.payload[4:])


def decode_zoom_position(reply: ViscaReply) -> int | None:
    """Zoom position from a CAM_ZoomPosInq answer, None if it is not one."""
    if reply.kind is not ViscaReplyKind.COMPLETION or reply.socket != 0 or len(reply.payload) != 4:
        return None
    return visca_from_nibbles(reply.payload, signed=False)


def decode_power(reply: ViscaReply) -> bool | None:
    """True (on) / False (standby) from a CAM_PowerInq answer, None if it is not one."""
    if reply.kind is not ViscaReplyKind.COMPLETION or reply.socket != 0 or len(reply.payload) != 1:
        return None
    return {0x02: True, 0x03: False}.get(reply.payload[0])


@dataclass(frozen=True, slots=True)
class ViscaVersion:
    """CAM_VersionInq answer: vendor id, model id (D30 ``0x0402``, D70 ``0x040E``), ROM, sockets."""

    vendor: int
    model: int
    rom: int
    sockets: int


def decode_version(reply: ViscaReply) -> ViscaVersion | None:
    """Version fields from a CAM_VersionInq answer, None if it is not one."""
    p = reply.payload
    if reply.kind is not ViscaReplyKind.COMPLETION or reply.socket != 0 or len(p) != 7:
        return None
    return ViscaVersion((p[0] << 8) | p[1], (p[2] << 8) | p[3], (p[4] << 8) | p[5], p[6])


# --------------------------------------------------------------------------------------------
# Canon VC-C4
# --------------------------------------------------------------------------------------------

VCC4_DEG_PER_UNIT = 0.1125
VCC4_PAN_LIMITS_DEG = (-98.0, 98.0)
VCC4_TILT_LIMITS_DEG = (-30.0, 88.0)
VCC4_ZOOM_MAX = 1960
VCC4_PAN_SLEW_LIMITS_DEGPS = (1.0, 90.0)
VCC4_TILT_SLEW_LIMITS_DEGPS = (1.0, 69.0)
VCC4_HFOV_WIDE_DEG = 47.5
VCC4_ZOOM_RATIO = 16.0


class Vcc4Command(int, Enum):
    """VC-C4 command bytes used by the driver."""

    PEDESTAL_INIT = 0x58
    SLEW_LIMIT_REQUEST = 0x59
    PAN_SLEW = 0x50
    TILT_SLEW = 0x51
    STOP = 0x53
    ANGLE_LIMIT_REQUEST = 0x5C
    PAN_TILT = 0x62
    PAN_TILT_REQUEST = 0x63
    RANGE_ASSIGN = 0x64
    HOST_CONTROL = 0x90
    POWER = 0xA0
    ZOOM_STOP = 0xA2
    ZOOM = 0xB3
    ZOOM_REQUEST = 0xB4


def vcc4_frame(command: int, params: bytes = b"", camera: int = 0) -> bytes:
    """``FF 30 3X 00 cmd params EF``: one VC-C4 command to camera ``X`` (0 for a single camera)."""
    if not 0 <= camera <= 9:
        raise ValueError(f"VC-C4 camera number must be 0..9, got {camera}")
    return bytes((0xFF, 0x30, 0x30 + camera, 0x00, command)) + params + b"\xef"


def vcc4_deg_to_units(deg: float) -> int:
    """Angle (degrees, positive right/up) → position value ``0x8000 + floor(deg/0.1125 + 0.49)``.

    ARIA's rounding (the protocol note's rule); not clamped, see :func:`vcc4_pan_tilt`.
    """
    return 0x8000 + math.floor(deg / VCC4_DEG_PER_UNIT + 0.49)


def vcc4_units_to_deg(units: int) -> float:
    """Position value → degrees; accepts values produced with floor or ARIA rounding."""
    return (units - 0x8000) * VCC4_DEG_PER_UNIT


def _hex4(value: int) -> bytes:
    return f"{value & 0xFFFF:04X}".encode("ascii")


def vcc4_power(on: bool, camera: int = 0) -> bytes:
    """Power the camera on or off."""
    return vcc4_frame(Vcc4Command.POWER, b"1" if on else b"0", camera)


def vcc4_host_control(camera: int = 0) -> bytes:
    """Enter host control mode; required before motion commands (else error ``39``)."""
    return vcc4_frame(Vcc4Command.HOST_CONTROL, b"0", camera)


def vcc4_init(camera: int = 0) -> bytes:
    """Pedestal initialise (re-home pan and tilt)."""
    return vcc4_frame(Vcc4Command.PEDESTAL_INIT, b"0", camera)


def vcc4_stop(camera: int = 0) -> bytes:
    """Stop pan and tilt motion."""
    return vcc4_frame(Vcc4Command.STOP, b"0", camera)


def vcc4_pan_tilt(pan_deg: float, tilt_deg: float, camera: int = 0) -> bytes:
    """Absolute pan/tilt in degrees (pan positive right), clamped to ±98° / −30…+88°."""
    pan = vcc4_deg_to_units(_clamp(pan_deg, *VCC4_PAN_LIMITS_DEG))
    tilt = vcc4_deg_to_units(_clamp(tilt_deg, *VCC4_TILT_LIMITS_DEG))
    return vcc4_frame(Vcc4Command.PAN_TILT, _hex4(pan) + _hex4(tilt), camera)


def vcc4_pan_tilt_request(camera: int = 0) -> bytes:
    """Ask for the pan/tilt position (14-byte answer)."""
    return vcc4_frame(Vcc4Command.PAN_TILT_REQUEST, b"", camera)


def vcc4_set_tilt_range(min_deg: float, max_deg: float, camera: int = 0) -> bytes:
    """Range assignment for tilt (the drivers use −30…+88°)."""
    params = b"1" + _hex4(vcc4_deg_to_units(min_deg)) + _hex4(vcc4_deg_to_units(max_deg))
    return vcc4_frame(Vcc4Command.RANGE_ASSIGN, params, camera)


def _slew(command: Vcc4Command, deg_s: float, limits: tuple[float, float], camera: int) -> bytes:
    units = math.floor(_clamp(deg_s, *limits) / VCC4_DEG_PER_UNIT + 0.49)
    return vcc4_frame(command, f"{units:03X}".encode("ascii"), camera)


def vcc4_pan_slew(deg_s: float, camera: int = 0) -> bytes:
    """Pan speed in degrees per second (clamped to 1…90)."""
    return _slew(Vcc4Command.PAN_SLEW, deg_s, VCC4_PAN_SLEW_LIMITS_DEGPS, camera)


def vcc4_tilt_slew(deg_s: float, camera: int = 0) -> bytes:
    """Tilt speed in degrees per second (clamped to 1…69)."""
    return _slew(Vcc4Command.TILT_SLEW, deg_s, VCC4_TILT_SLEW_LIMITS_DEGPS, camera)


def vcc4_zoom(position: int, camera: int = 0) -> bytes:
    """Absolute zoom, 0 (wide) … 1960 (optical tele), clamped."""
    return vcc4_frame(Vcc4Command.ZOOM, _hex4(int(_clamp(position, 0, VCC4_ZOOM_MAX))), camera)


def vcc4_zoom_request(camera: int = 0) -> bytes:
    """Ask for the zoom position (10-byte answer); with the ``EF`` footer ROS-p2os forgets."""
    return vcc4_frame(Vcc4Command.ZOOM_REQUEST, b"0", camera)


def vcc4_zoom_stop(camera: int = 0) -> bytes:
    """Stop zooming."""
    return vcc4_frame(Vcc4Command.ZOOM_STOP, b"0", camera)


class Vcc4Status(int, Enum):
    """First error byte of a VC-C4 answer."""

    OK = 0x30
    BUSY = 0x31
    ILLEGAL_PARAMETER = 0x35
    NOT_HOST_CONTROL = 0x39


@dataclass(frozen=True, slots=True)
class Vcc4Reply:
    """One VC-C4 answer: error bytes and the ASCII data between them and ``EF``."""

    e0: int
    e1: int
    data: bytes

    @property
    def ok(self) -> bool:
        return self.e0 == Vcc4Status.OK

    @property
    def busy(self) -> bool:
        return self.e0 == Vcc4Status.BUSY


def parse_vcc4_reply(packet: bytes) -> Vcc4Reply | None:
    """Decode a 6/10/14-byte ``FE 30 3X e0 e1 [data] EF`` answer; None if malformed."""
    if len(packet) not in (6, 10, 14) or packet[0] != 0xFE or packet[-1] != 0xEF:
        return None
    if packet[1] != 0x30 or not 0x30 <= packet[2] <= 0x39:
        return None
    return Vcc4Reply(packet[3], packet[4], bytes(packet[5:-1]))


def split_vcc4_stream(buffer: bytes) -> tuple[list[bytes], bytes]:
    """Cut a byte stream into ``FE … EF`` answers; returns (answers, unfinished rest)."""
    packets: list[bytes] = []
    i = 0
    n = len(buffer)
    while i < n:
        start = buffer.find(b"\xfe", i)
        if start < 0:
            return packets, b""
        end = buffer.find(b"\xef", start + 1)
        if end < 0:
            rest = bytes(buffer[start:])
            return packets, rest if len(rest) < 14 else b""
        packets.append(bytes(buffer[start : end + 1]))
        i = end + 1
    return packets, b""


def _parse_hex(data: bytes) -> int | None:
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        return None
    if len(text) != 4 or any(c not in "0123456789abcdefABCDEF" for c in text):
        return None
    return int(text, 16)


def decode_vcc4_pan_tilt(reply: Vcc4Reply) -> tuple[float, float] | None:
    """(pan_deg, tilt_deg) from a pan/tilt position answer, None if it is not one."""
    if not reply.ok or len(reply.data) != 8:
        return None
    pan, tilt = _parse_hex(reply.data[:4]), _parse_hex(reply.data[4:])
    if pan is None or tilt is None:
        return None
    return vcc4_units_to_deg(pan), vcc4_units_to_deg(tilt)


def decode_vcc4_zoom(reply: Vcc4Reply) -> int | None:
    """Zoom position from a zoom position answer, None if it is not one."""
    if not reply.ok or len(reply.data) != 4:
        return None
    return _parse_hex(reply.data)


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
# Control lines
# --------------------------------------------------------------------------------------------


class ControlLine(Protocol):
    """The camera's serial line: bytes out, bytes in (never blocking)."""

    def write(self, data: bytes) -> None:
        """Send camera bytes."""

    def read(self) -> bytes:
        """Camera bytes received since the last read (possibly none); never blocks."""
        ...

    def request(self, count: int) -> None:
        """Tell the line that ``count`` reply bytes are expected (P2OS must ask for them)."""

    def close(self) -> None:
        """Release the line."""


TTY2_MAX_BYTES = 195
GETAUX_MAX_BYTES = 200


class AuxControlLine:
    """A camera on the robot's AUX port: writes go through P2OS, replies are fed back.

    ``send(data)`` must send the bytes as one P2OS ``TTY2`` (42) string packet and
    ``request(count)`` must send ``GETAUX count`` (43) so that P2OS returns buffered camera
    bytes in a ``SERAUX`` packet (with the P2OS driver: ``conn.send_aux``, ``conn.request_aux``).
    The base driver calls :meth:`feed` with the camera bytes of every SERAUX packet (from its
    reader thread); :meth:`read` drains what was fed. Without ``request`` the line is
    unidirectional (a common wiring: the AUX receive line is often not connected).
    """

    def __init__(
        self,
        send: Callable[[bytes], object],
        request: Callable[[int], object] | None = None,
    ) -> None:
        self._send = send
        self._request = request
        self._lock = threading.Lock()
        self._rx = bytearray()

    def write(self, data: bytes) -> None:
        """Send camera bytes; split only if they exceed one TTY2 packet (never for a camera)."""
        for i in range(0, len(data), TTY2_MAX_BYTES):
            self._send(bytes(data[i : i + TTY2_MAX_BYTES]))

    def feed(self, data: bytes) -> None:
        """Camera bytes that arrived in a SERAUX packet (called from the base driver)."""
        with self._lock:
            self._rx += data
            del self._rx[:-1024]  # bounded: a camera never has more than a few replies queued

    def read(self) -> bytes:
        with self._lock:
            out = bytes(self._rx)
            self._rx.clear()
        return out

    def request(self, count: int) -> None:
        if count > 0 and self._request is not None:
            self._request(min(count, GETAUX_MAX_BYTES))

    def close(self) -> None:
        """Nothing to release: the base driver owns the robot link."""


class SerialControlLine:
    """A camera on a host serial port or pyserial URL (9600 8N1, no flow control)."""

    def __init__(self, url: str, baudrate: int = 9600) -> None:
        import serial  # pyserial; imported here so codec users need not have it

        try:
            self._port = serial.serial_for_url(
                url,
                baudrate=baudrate,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=0,
                write_timeout=1.0,
                rtscts=False,
                xonxoff=False,
                dsrdtr=False,
            )
        except serial.SerialException as e:
            text = str(e)
            if "Permission denied" in text or "Errno 13" in text:
                raise PermissionDeniedOnPort(
                    f"camera port {url}: permission denied (add this user to the dialout group)"
                ) from e
            raise DeviceNotFound(f"camera port {url} cannot be opened: {text}") from e
        except ValueError as e:
            raise DeviceNotFound(f"camera port {url!r} is not a valid port or URL: {e}") from e

    def write(self, data: bytes) -> None:
        self._port.write(data)

    def read(self) -> bytes:
        n = self._port.in_waiting
        return bytes(self._port.read(n)) if n else b""

    def request(self, count: int) -> None:
        """Replies arrive by themselves on a host port."""

    def close(self) -> None:
        self._port.close()


# --------------------------------------------------------------------------------------------
# PTZ units: the model-specific part of the controller
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Outgoing:
    """One camera message and how many reply bytes to ask P2OS for (0: none expected)."""

    data: bytes
    reply_bytes: int = 0


class PtzUnit(Protocol):
    """Model-specific messages and reply decoding for :class:`PtzController`."""

    @property
    def pan_limits_rad(self) -> tuple[float, float]: ...

    @property
    def tilt_limits_rad(self) -> tuple[float, float]: ...

    @property
    def max_rates_radps(self) -> tuple[float, float]:
        """Pan and tilt slew rates used for pose prediction."""
        ...

    @property
    def hfov_wide_rad(self) -> float: ...

    @property
    def zoom_ratio(self) -> float: ...

    def startup(self) -> list[Outgoing]: ...

    def pan_tilt(self, pose: PtzPose) -> list[Outgoing]:
        """Messages that move pan and tilt to ``pose``."""
        ...

    def zoom(self, zoom: float) -> list[Outgoing]:
        """Messages that set zoom (0 wide … 1 tele)."""
        ...

    def stop(self) -> list[Outgoing]: ...

    def inquire(self) -> list[Outgoing]: ...

    def shutdown(self) -> list[Outgoing]: ...

    def feed(self, data: bytes) -> list[tuple[str, float]]:
        """Decode reply bytes into ``("pan"|"tilt"|"zoom"|"error"|"busy"|"ack", value)`` events.

        Angles in rad (agent convention), zoom in [0, 1], errors as the camera's code; "busy"
        means the last message must be sent again; "ack" is any other valid answer (it proves
        the line is bidirectional).
        """
        ...


class ViscaPtz:
    """Sony EVI-D30/D70 messages and replies in agent units."""

    def __init__(
        self,
        model: ViscaModel = EVI_D30,
        address: int = 1,
        pan_speed: int | None = None,
        tilt_speed: int | None = None,
        inverted: bool = False,
    ) -> None:
        self.model = model
        self.address = address
        self.pan_speed = pan_speed or model.pan_speed_max
        self.tilt_speed = tilt_speed or model.tilt_speed_max
        self.inverted = inverted
        self._rx = b""

    @property
    def pan_limits_rad(self) -> tuple[float, float]:
        lo, hi = self.model.pan_limits_deg
        return math.radians(lo), math.radians(hi)

    @property
    def tilt_limits_rad(self) -> tuple[float, float]:
        lo, hi = self.model.tilt_limits_deg
        return (math.radians(-hi), math.radians(-lo)) if self.inverted else (
            math.radians(lo),
            math.radians(hi),
        )

    @property
    def max_rates_radps(self) -> tuple[float, float]:
        return math.radians(3.33 * self.pan_speed), math.radians(2.5 * self.tilt_speed)

    @property
    def hfov_wide_rad(self) -> float:
        return math.radians(self.model.hfov_wide_deg)

    @property
    def zoom_ratio(self) -> float:
        return self.model.zoom_ratio

    def startup(self) -> list[Outgoing]:
        return [
            Outgoing(visca_if_clear() + visca_address_set(), 9),
            Outgoing(visca_power(True, self.address), 6),
            *self.pan_tilt(PtzPose()),
            *self.zoom(0.0),
        ]

    def pan_tilt(self, pose: PtzPose) -> list[Outgoing]:
        m = self.model
        pan = visca_pan_deg_to_units(robot_pan_to_camera_deg(pose.pan_rad, self.inverted), m)
        tilt = visca_tilt_deg_to_units(robot_tilt_to_camera_deg(pose.tilt_rad, self.inverted), m)
        msg = pan_tilt_absolute(pan, tilt, self.pan_speed, self.tilt_speed, self.address, m)
        return [Outgoing(msg, 3)]

    def zoom(self, zoom: float) -> list[Outgoing]:
        units = round(_clamp(zoom, 0.0, 1.0) * self.model.zoom_max)
        return [Outgoing(zoom_direct(units, self.address, self.model.zoom_max), 3)]

    def stop(self) -> list[Outgoing]:
        return [Outgoing(pan_tilt_stop(self.pan_speed, self.tilt_speed, self.address, self.model), 3)]

    def inquire(self) -> list[Outgoing]:
        return [
            Outgoing(pan_tilt_inquiry(self.address), 11),
            Outgoing(zoom_inquiry(self.address), 7),
        ]

    def shutdown(self) -> list[Outgoing]:
        off = Outgoing(visca_power(False, self.address), 6)
        return [*self.pan_tilt(PtzPose()), *self.zoom(0.0), off]

    def feed(self, data: bytes) -> list[tuple[str, float]]:
        packets, self._rx = split_visca_stream(self._rx + data)
        events: list[tuple[str, float]] = []
        for packet in packets:
            reply = parse_visca_reply(packet)
            if reply is None:
                log.debug("ignoring malformed VISCA packet %s", packet.hex())
                continue
            if reply.kind is ViscaReplyKind.ERROR:
                if reply.error == ViscaError.BUFFER_FULL:
                    events.append(("busy", 0.0))
                elif reply.error != ViscaError.CANCELLED:
                    events.append(("error", float(reply.error or 0)))
                continue
            pt = decode_pan_tilt_position(reply)
            if pt is not None:
                pan_deg = visca_pan_units_to_deg(pt[0], self.model)
                tilt_deg = visca_tilt_units_to_deg(pt[1], self.model)
                sign = -1.0 if self.inverted else 1.0
                events.append(("pan", camera_pan_deg_to_robot(pan_deg, self.inverted)))
                events.append(("tilt", sign * math.radians(tilt_deg)))
                continue
            zoom = decode_zoom_position(reply)
            if zoom is not None:
                events.append(("zoom", _clamp(zoom / self.model.zoom_max, 0.0, 1.0)))
            else:
                events.append(("ack", 0.0))
        return events


class Vcc4Ptz:
    """Canon VC-C4 messages and replies in agent units."""

    def __init__(
        self,
        camera: int = 0,
        pan_slew_degps: float = 90.0,
        tilt_slew_degps: float = 69.0,
        inverted: bool = False,
    ) -> None:
        self.camera = camera
        self.pan_slew_degps = pan_slew_degps
        self.tilt_slew_degps = tilt_slew_degps
        self.inverted = inverted
        self._rx = b""

    @property
    def pan_limits_rad(self) -> tuple[float, float]:
        return math.radians(VCC4_PAN_LIMITS_DEG[0]), math.radians(VCC4_PAN_LIMITS_DEG[1])

    @property
    def tilt_limits_rad(self) -> tuple[float, float]:
        lo, hi = VCC4_TILT_LIMITS_DEG
        return (math.radians(-hi), math.radians(-lo)) if self.inverted else (
            math.radians(lo),
            math.radians(hi),
        )

    @property
    def max_rates_radps(self) -> tuple[float, float]:
        return math.radians(self.pan_slew_degps), math.radians(self.tilt_slew_degps)

    @property
    def hfov_wide_rad(self) -> float:
        return math.radians(VCC4_HFOV_WIDE_DEG)

    @property
    def zoom_ratio(self) -> float:
        return VCC4_ZOOM_RATIO

    def startup(self) -> list[Outgoing]:
        c = self.camera
        return [
            Outgoing(vcc4_power(True, c), 6),
            Outgoing(vcc4_host_control(c), 6),
            Outgoing(vcc4_init(c), 6),
            Outgoing(vcc4_set_tilt_range(*VCC4_TILT_LIMITS_DEG, camera=c), 6),
            Outgoing(vcc4_pan_slew(self.pan_slew_degps, c), 6),
            Outgoing(vcc4_tilt_slew(self.tilt_slew_degps, c), 6),
            *self.pan_tilt(PtzPose()),
            *self.zoom(0.0),
        ]

    def pan_tilt(self, pose: PtzPose) -> list[Outgoing]:
        pan = robot_pan_to_camera_deg(pose.pan_rad, self.inverted)
        tilt = robot_tilt_to_camera_deg(pose.tilt_rad, self.inverted)
        return [Outgoing(vcc4_pan_tilt(pan, tilt, self.camera), 6)]

    def zoom(self, zoom: float) -> list[Outgoing]:
        units = round(_clamp(zoom, 0.0, 1.0) * VCC4_ZOOM_MAX)
        return [Outgoing(vcc4_zoom(units, self.camera), 6)]

    def stop(self) -> list[Outgoing]:
        return [Outgoing(vcc4_stop(self.camera), 6)]

    def inquire(self) -> list[Outgoing]:
        return [
            Outgoing(vcc4_pan_tilt_request(self.camera), 14),
            Outgoing(vcc4_zoom_request(self.camera), 10),
        ]

    def shutdown(self) -> list[Outgoing]:
        off = Outgoing(vcc4_power(False, self.camera), 6)
        return [*self.pan_tilt(PtzPose()), *self.zoom(0.0), off]

    def feed(self, data: bytes) -> list[tuple[str, float]]:
        packets, self._rx = split_vcc4_stream(self._rx + data)
        events: list[tuple[str, float]] = []
        for packet in packets:
            reply = parse_vcc4_reply(packet)
            if reply is None:
                log.debug("ignoring malformed VC-C4 answer %s", packet.hex())
                continue
            if reply.busy:
                events.append(("busy", 0.0))
                continue
            if not reply.ok:
                events.append(("error", float(reply.e0)))
                continue
            pt = decode_vcc4_pan_tilt(reply)
            if pt is not None:
                sign = -1.0 if self.inverted else 1.0
                events.append(("pan", camera_pan_deg_to_robot(pt[0], self.inverted)))
                events.append(("tilt", sign * math.radians(pt[1])))
                continue
            zoom = decode_vcc4_zoom(reply)
            if zoom is not None:
                events.append(("zoom", _clamp(zoom / VCC4_ZOOM_MAX, 0.0, 1.0)))
            else:
                events.append(("ack", 0.0))
        return events


# --------------------------------------------------------------------------------------------
# Controller: pacing, pose tracking
# --------------------------------------------------------------------------------------------


class PtzController:
    """Sends a PTZ unit's messages over a line at the camera's pace and tracks its pose.

    A "busy" answer (VC-C4 ``31``, VISCA buffer full) re-sends the last message, at most
    ``max_retries`` times.

    Not thread-safe by itself: one thread calls :meth:`service`; :meth:`set_target` may be
    called from another (it only swaps an immutable value).
    """

    def __init__(
        self,
        line: ControlLine,
        unit: PtzUnit,
        command_interval_s: float = 0.3,
        inquiry_interval_s: float = 1.0,
        min_step_rad: float = math.radians(0.5),
        max_retries: int = 5,
    ) -> None:
        self.line = line
        self.unit = unit
        self.command_interval_s = command_interval_s
        self.inquiry_interval_s = inquiry_interval_s
        self.min_step_rad = min_step_rad
        self._queue: collections.deque[Outgoing] = collections.deque(unit.startup())
        self._target = PtzPose()
        self._sent = PtzPose()  # the start-up sequence centres the camera and zooms out
        self._estimate = PtzPose()
        self._last_send_s = -math.inf
        self._last_inquiry_s = -math.inf
        self._last_service_s: float | None = None
        self.bidirectional = False
        self.last_error: str | None = None
        self.max_retries = max_retries
        self._last_msg: Outgoing | None = None
        self._retries = 0

    def set_target(self, pose: PtzPose) -> None:
        """Where the camera should point; clamped to the unit's limits."""
        plo, phi = self.unit.pan_limits_rad
        tlo, thi = self.unit.tilt_limits_rad
        self._target = PtzPose(
            _clamp(pose.pan_rad, plo, phi),
            _clamp(pose.tilt_rad, tlo, thi),
            _clamp(pose.zoom, 0.0, 1.0),
        )

    @property
    def target(self) -> PtzPose:
        return self._target

    @property
    def pose(self) -> PtzPose:
        """Best current estimate: last reported pose, advanced toward the sent target."""
        return self._estimate

    def _moves(self, target: PtzPose) -> tuple[list[Outgoing], PtzPose]:
        """Messages for what changed since the last sent pose, and the pose sent after them."""
        sent = self._sent
        out: list[Outgoing] = []
        pan, tilt, zoom = sent.pan_rad, sent.tilt_rad, sent.zoom
        if (
            abs(target.pan_rad - pan) >= self.min_step_rad
            or abs(target.tilt_rad - tilt) >= self.min_step_rad
        ):
            out += self.unit.pan_tilt(target)
            pan, tilt = target.pan_rad, target.tilt_rad
        if abs(target.zoom - zoom) >= 0.01:
            out += self.unit.zoom(target.zoom)
            zoom = target.zoom
        return out, PtzPose(pan, tilt, zoom)

    def service(self, now_s: float) -> None:
        """Read replies, update the pose estimate, send the next message when due."""
        dt = 0.0 if self._last_service_s is None else now_s - self._last_service_s
        self._last_service_s = now_s
        goal = self._sent
        pan_rate, tilt_rate = self.unit.max_rates_radps
        est = self._estimate
        self._estimate = PtzPose(
            slew_toward(est.pan_rad, goal.pan_rad, pan_rate, dt),
            slew_toward(est.tilt_rad, goal.tilt_rad, tilt_rate, dt),
            slew_toward(est.zoom, goal.zoom, 0.5, dt),
        )
        data = self.line.read()
        if data:
            self._apply(self.unit.feed(data))
        if now_s - self._last_send_s < self.command_interval_s:
            return
        if not self._queue:
            moves, sent = self._moves(self._target)
            if moves:
                self._sent = sent
                self._queue.extend(moves)
            elif self.bidirectional and now_s - self._last_inquiry_s >= self.inquiry_interval_s:
                self._last_inquiry_s = now_s
                self._queue.extend(self.unit.inquire())
        if self._queue:
            msg = self._queue.popleft()
            if msg is not self._last_msg:
                self._retries = 0
            self._last_msg = msg
            self.line.write(msg.data)
            self.line.request(msg.reply_bytes)
            self._last_send_s = now_s

    def _apply(self, events: Sequence[tuple[str, float]]) -> None:
        est = self._estimate
        pan, tilt, zoom = est.pan_rad, est.tilt_rad, est.zoom
        for name, value in events:
            self.bidirectional = True
            if name == "pan":
                pan = value
            elif name == "tilt":
                tilt = value
            elif name == "zoom":
                zoom = value
            elif name == "error":
                self.last_error = f"camera reported error code 0x{int(value):02x}"
                log.warning("%s", self.last_error)
            elif name == "busy" and self._last_msg is not None and self._retries < self.max_retries:
                self._retries += 1
                self._queue.appendleft(self._last_msg)
        self._estimate = PtzPose(pan, tilt, zoom)

    def shutdown(self) -> None:
        """Centre, zoom out and power off (best effort, without pacing: the line is closing)."""
        for msg in self.unit.shutdown():
            self.line.write(msg.data)


# --------------------------------------------------------------------------------------------
# Aiming: tracking and search sweep (pure)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AimConfig:
    """How the camera aims itself: track a recent detection, else sweep.

    ``gain`` is the fraction of the bearing error corrected per update; ``hold_s`` how long a
    lost evader's last bearing is kept; the sweep is a triangle wave of ``sweep_amplitude_rad``
    around the robot heading with period ``sweep_period_s``.
    """

    gain: float = 0.7
    deadband_rad: float = math.radians(2.0)
    min_confidence: float = 0.5
    hold_s: float = 2.0
    sweep_amplitude_rad: float = math.radians(90.0)
    sweep_period_s: float = 8.0


def tracking_pan(current_pan_rad: float, target_bearing_rad: float, cfg: AimConfig) -> float:
    """Next pan that brings a target at ``target_bearing_rad`` (robot frame) toward the centre."""
    err = wrap_angle(target_bearing_rad - current_pan_rad)
    if abs(err) <= cfg.deadband_rad:
        return current_pan_rad
    return current_pan_rad + cfg.gain * err


def sweep_pan(t_s: float, cfg: AimConfig) -> float:
    """Triangle-wave search pan at time ``t_s``: 0 → +A → −A → 0 over one period."""
    phase = (t_s / cfg.sweep_period_s) % 1.0
    tri = 4.0 * phase if phase < 0.25 else 2.0 - 4.0 * phase if phase < 0.75 else 4.0 * phase - 4.0
    return cfg.sweep_amplitude_rad * tri


def best_detection_bearing(dset: DetectionSet, min_confidence: float) -> float | None:
    """Bearing of the most confident detection at or above ``min_confidence``, if any."""
    best = max(dset.detections, key=lambda d: d.confidence, default=None)
    if best is None or best.confidence < min_confidence:
        return None
    return best.bearing_rad


def aim_pan(
    now_s: float, current_pan_rad: float, last_seen: tuple[float, float] | None, cfg: AimConfig
) -> float:
    """Pan target: track ``last_seen = (stamp_s, bearing_rad)`` while fresh, else sweep."""
    if last_seen is not None and now_s - last_seen[0] <= cfg.hold_s:
        return tracking_pan(current_pan_rad, last_seen[1], cfg)
    return sweep_pan(now_s, cfg)


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------


class Frames(Protocol):
    """Anything that yields BGR frames: OpenCV capture, a recording, a test fake."""

    def read(self) -> NDArray[np.uint8] | None:
        """The next frame (blocks up to one frame period), None if none could be read."""
        ...

    def close(self) -> None: ...


def parse_video_source(source: str | int) -> str | int:
    """``"0"`` or ``0`` → device index 0; anything else (V4L2 path, file, URL) unchanged."""
    if isinstance(source, int):
        return source
    return int(source) if source.strip().isdigit() else source


class FrameSource:
    """Frames from OpenCV ``VideoCapture``: a device index, a V4L2 path or a stream URL."""

    def __init__(self, source: str | int, width_px: int = 320, height_px: int = 240) -> None:
        import cv2

        src = parse_video_source(source)
        if isinstance(src, str) and src.startswith("/dev/") and not os.path.exists(src):
            raise DeviceNotFound(f"camera {src} does not exist (is the camera plugged in?)")
        self._cap = cv2.VideoCapture(src)
        if not self._cap.isOpened():
            self._cap.release()
            raise DeviceNotFound(
                f"no camera at {source!r}: give a device index (0), a V4L2 path (/dev/video0) "
                "or a stream URL"
            )
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width_px)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height_px)
        self.width_px = width_px
        self.height_px = height_px

    def read(self) -> NDArray[np.uint8] | None:
        """The next frame resized to the configured resolution, None on a failed grab."""
        import cv2

        ok, frame = self._cap.read()
        if not ok or frame is None:
            return None
        if frame.shape[1] != self.width_px or frame.shape[0] != self.height_px:
            frame = cv2.resize(frame, (self.width_px, self.height_px), interpolation=cv2.INTER_AREA)
        return np.asarray(frame, dtype=np.uint8)

    def close(self) -> None:
        self._cap.release()


# --------------------------------------------------------------------------------------------
# The CameraDriver
# --------------------------------------------------------------------------------------------


class PtzModelName(StrEnum):
    """Supported camera models."""

    EVI_D30 = "evi-d30"
    EVI_D70 = "evi-d70"
    VCC4 = "vc-c4"


@dataclass(frozen=True, slots=True)
class PtzCameraConfig:
    """Configuration of a real PTZ camera.

    ``video`` is an OpenCV source (device index, V4L2 path, stream URL); ``serial_url`` a pyserial
    port/URL for the control line, or None when the camera hangs on the robot's AUX port.
    ``hfov_wide_deg`` overrides the model's field of view at zoom 0 (calibrate it on the camera).
    """

    model: PtzModelName = PtzModelName.EVI_D30
    video: str | int = 0
    width_px: int = 320
    height_px: int = 240
    hfov_wide_deg: float | None = None
    serial_url: str | None = None
    inverted_mount: bool = False
    command_interval_s: float = 0.3
    max_range_m: float = 8.0
    queue_size: int = 16
    aim: AimConfig = field(default_factory=AimConfig)


def make_unit(model: PtzModelName, inverted: bool = False) -> PtzUnit:
    """The PTZ unit for a model name."""
    if model is PtzModelName.VCC4:
        return Vcc4Ptz(inverted=inverted)
    return ViscaPtz(EVI_D70 if model is PtzModelName.EVI_D70 else EVI_D30, inverted=inverted)


class PtzCameraDriver:
    """A real PTZ camera as a :class:`~agent.ports.CameraDriver`.

    A worker thread grabs frames, attaches the pan the camera had at that moment, runs the marker
    detector (with laser range when ``scan_source`` gives a scan) and services the control line.
    ``point`` aims the camera by hand; ``track`` lets it track/sweep by itself (:func:`aim_pan`).
    """

    def __init__(
        self,
        config: PtzCameraConfig,
        line: ControlLine,
        frames: Frames,
        detection: MarkerConfig | None = None,
        scan_source: Callable[[], LaserScan | None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        unit = make_unit(config.model, config.inverted_mount)
        hfov = (
            math.radians(config.hfov_wide_deg)
            if config.hfov_wide_deg is not None
            else unit.hfov_wide_rad
        )
        self.camera = CameraModel(
            width_px=config.width_px,
            height_px=config.height_px,
            hfov_wide_rad=hfov,
            zoom_ratio=unit.zoom_ratio,
        )
        self.controller = PtzController(line, unit, config.command_interval_s)
        self.detector = MarkerDetector(self.camera, detection or MarkerConfig())
        self._line = line
        self._frames = frames
        self._scan_source = scan_source
        self._clock = clock
        self._out: collections.deque[DetectionSet] = collections.deque(maxlen=config.queue_size)
        self._lock = threading.Lock()
        self._auto = False
        self._last_seen: tuple[float, float] | None = None
        self._fault: str | None = None
        self._closed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ptz-camera", daemon=True)
        self._thread.start()

    @classmethod
    def open(
        cls,
        config: PtzCameraConfig,
        aux: AuxControlLine | None = None,
        detection: MarkerConfig | None = None,
        scan_source: Callable[[], LaserScan | None] | None = None,
    ) -> PtzCameraDriver:
        """Open the camera and its control line: ``config.serial_url`` if set, else ``aux``.

        Raises DeviceNotFound when the video device or the serial port is missing.
        """
        line: ControlLine
        if config.serial_url is not None:
            line = SerialControlLine(config.serial_url)
        elif aux is not None:
            line = aux
        else:
            raise DriverError("PTZ camera needs serial_url in its config or the robot's AUX port")
        try:
            frames = FrameSource(config.video, config.width_px, config.height_px)
        except DriverError:
            line.close()
            raise
        return cls(config, line, frames, detection, scan_source)

    @property
    def fault(self) -> str | None:
        return self._fault or self.controller.last_error

    def point(self, pan_rad: float, tilt_rad: float, zoom: float) -> None:
        """Aim by hand (leaves tracking mode)."""
        self._auto = False
        self.controller.set_target(PtzPose(pan_rad, tilt_rad, zoom))

    def track(self, enabled: bool = True) -> None:
        """Let the camera follow the evader on its own and sweep while it is not seen."""
        self._auto = enabled

    @property
    def pose(self) -> PtzPose:
        """Current camera pose estimate (reported by the camera when its answers arrive)."""
        return self.controller.pose

    def poll(self) -> list[DetectionSet]:
        with self._lock:
            out = list(self._out)
            self._out.clear()
        return out

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception as e:  # the worker must survive a bad frame or a line hiccup
                self._fault = f"camera worker: {e}"
                log.exception("camera worker step failed")
                self._stop.wait(0.5)

    def _step(self) -> None:
        frame = self._frames.read()
        now = self._clock()
        self.controller.service(now)
        if frame is None:
            self._fault = "no frame from the camera"
            self._stop.wait(0.1)
            return
        self._fault = None
        pose = self.controller.pose
        scan = self._scan_source() if self._scan_source is not None else None
        dset = self.detector.detect(
            frame, pose.pan_rad, pose.zoom, scan=scan, stamp_s=now,
            max_range_m=self.config.max_range_m, tilt_rad=pose.tilt_rad,
        )
        with self._lock:
            self._out.append(dset)
        if self._auto:
            bearing = best_detection_bearing(dset, self.config.aim.min_confidence)
            if bearing is not None:
                self._last_seen = (now, bearing)
            target = self.controller.target
            pan = aim_pan(now, pose.pan_rad, self._last_seen, self.config.aim)
            self.controller.set_target(PtzPose(pan, target.tilt_rad, target.zoom))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            self.controller.shutdown()
        except Exception as e:  # closing must not raise: the camera is being abandoned anyway
            log.warning("PTZ shutdown failed: %s", e)
        self._frames.close()
        self._line.close()
