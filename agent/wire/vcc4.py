"""Canon VC-C4 codec (pure: bytes only).

Builders frame one command as ``FF 30 3X 00 cmd params EF`` with ASCII-hex parameters and
positions as ``0x8000 + degrees / 0.1125`` (ARIA's rounding); :func:`split_vcc4_stream` cuts the
reply stream into ``FE … EF`` answers and :func:`parse_vcc4_reply` and the ``decode_*``
functions read them, returning None rather than raising for anything malformed. Angles here are
the camera's own: pan positive to the camera's right, tilt up, in degrees; the agent's
convention is applied by the driver (:mod:`agent.drivers.ptz_units`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

VCC4_DEG_PER_UNIT = 0.1125
VCC4_PAN_LIMITS_DEG = (-98.0, 98.0)
VCC4_TILT_LIMITS_DEG = (-30.0, 88.0)
VCC4_ZOOM_MAX = 1960
VCC4_PAN_SLEW_LIMITS_DEGPS = (1.0, 90.0)
VCC4_TILT_SLEW_LIMITS_DEGPS = (1.0, 69.0)
VCC4_HFOV_WIDE_DEG = 47.5
VCC4_ZOOM_RATIO = 16.0


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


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

