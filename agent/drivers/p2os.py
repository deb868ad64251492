"""P2OS: the Pioneer 2DX microcontroller protocol, as a pure codec and as a base driver.

The codec half (framing, checksum, command arguments, SIP/CONFIG/SERAUX decoding, and the
robot-side encoders the emulator uses, including MobileSim's laser and SIMSTAT packets) is made
of pure functions over ``bytes``. The driver half opens any pyserial URL: a serial device
(the robot), ``socket://host:8101`` (MobileSim / AMRISim or ``sim_agent.emulators.p2os``) or
``loop://``.

Wire facts follow the ActivMedia P2OS manual, ARIA and MobileSim as written up in the project's
protocol notes (``p2os.md``, ``mobilesim.md``). Where the references disagree these rules are
ours: VEL2 is sent in Player's form (always 0x3B, raw bytes, each wheel clamped to +-127) and
ARIA's sign-and-magnitude form is accepted when decoding; X/Y are 15-bit with ARIA's delta
unwrapping; the compass is ``raw * 2`` degrees.

Units: the wire carries mm, mm/s, degrees and firmware "conversion factor" units; everything
this module hands out is SI (m, m/s, rad, rad/s, V, s).
"""

from __future__ import annotations

import atexit
import errno
import logging
import math
import signal
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import IntEnum
from types import FrameType, MappingProxyType
from typing import Any, Protocol

import numpy as np
import serial

from agent.ports import DeviceNotFound, DriverError, PermissionDeniedOnPort, ProtocolError
from agent.types import BeamFlag, LaserScan, Odometry, Pose2, readonly, wrap_angle

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------------------------

HEADER = b"\xfa\xfb"
MAX_PAYLOAD = 198
"""Largest payload (type/command byte included): the byte count N = payload + 2 must be <= 200."""
MAX_BYTE_COUNT = MAX_PAYLOAD + 2
MIN_BYTE_COUNT = 3

ARG_INT = 0x3B
"""Argument type byte: non-negative integer, magnitude follows little-endian."""
ARG_NEGINT = 0x1B
"""Argument type byte: negative integer, the magnitude (not two's complement) follows."""
ARG_STR = 0x2B
"""Argument type byte: a length byte then that many raw bytes (no terminator)."""

INT_ARG_LIMIT = 32767


class Cmd(IntEnum):
    """Client command numbers (ARIA ``ArCommands.h``; 224+ are MobileSim extensions)."""

    SYNC0 = 0
    PULSE = 0
    SYNC1 = 1
    OPEN = 1
    SYNC2 = 2
    CLOSE = 2
    POLLING = 3
    ENABLE = 4
    SETA = 5
    SETV = 6
    SETO = 7
    MOVE = 8
    ROTATE = 9
    SETRV = 10
    VEL = 11
    HEAD = 12
    DHEAD = 13
    SAY = 15
    JOYINFO = 17
    CONFIG = 18
    ENCODER = 19
    RVEL = 21
    DCHEAD = 22
    SETRA = 23
    SONAR = 28
    STOP = 29
    DIGOUT = 30
    VEL2 = 32
    GRIPPER = 33
    ADSEL = 35
    OLD_LRF_ENABLE = 35
    GRIPPERVAL = 36
    OLD_LRF_CFG_START = 36
    GRIPREQUEST = 37
    OLD_LRF_CFG_END = 37
    OLD_LRF_CFG_INC = 38
    IOREQUEST = 40
    PTUPOS = 41
    TTY2 = 42
    GETAUX = 43
    BUMP_STALL = 44
    TCM2 = 45
    JOYDRIVE = 47
    HOSTBAUD = 50
    AUX1BAUD = 51
    AUX2BAUD = 52
    E_STOP = 55
    E_STALL = 56
    GYRO = 58
    TTY3 = 66
    GETAUX2 = 67
    BATTEST = 250
    SIM_SET_POSE = 224
    SIM_RESET = 225
    SIM_LRF_ENABLE = 230
    SIM_LRF_SET_FOV_START = 231
    SIM_LRF_SET_FOV_END = 232
    SIM_LRF_SET_RES = 233
    SIM_CTRL = 236
    SIM_STAT = 237
    SIM_MESSAGE = 238
    SIM_EXIT = 239


class PacketType(IntEnum):
    """Robot-to-host packet type bytes (the first payload byte)."""

    SYNC0 = 0x00
    SYNC1 = 0x01
    SYNC2 = 0x02
    CONFIG = 0x20
    SIP_STOPPED = 0x32
    SIP_MOVING = 0x33
    SIM_LASER = 0x60
    SIM_LASER_EXT = 0x61
    SIM_STAT = 0x62
    SERAUX = 0xB0
    SERAUX2 = 0xB8


SIP_TYPES = range(0x30, 0x40)
"""Every type byte whose high nibble is 3 is a standard SIP (MobileSim always sends 0x32)."""


def is_sip_type(packet_type: int) -> bool:
    """True for standard SIP type bytes (0x30-0x3F)."""
    return packet_type in SIP_TYPES


class P2osDecodeError(ProtocolError, ValueError):
    """A payload does not have the layout its type byte promises."""


def checksum(payload: bytes) -> int:
    """P2OS checksum of a payload (type/command byte first, checksum not included).

    Consecutive byte pairs are summed as big-endian 16-bit words modulo 2**16 (the carry is
    dropped); an odd trailing byte is XORed into the low byte. The result is sent high byte first.
    """
    c = 0
    n = len(payload)
    for i in range(0, n - 1, 2):
        c = (c + ((payload[i] << 8) | payload[i + 1])) & 0xFFFF
    if n & 1:
        c ^= payload[-1]
    return c


def build_packet(payload: bytes) -> bytes:
    """Frame a payload: ``FA FB``, byte count (payload + 2), payload, checksum (high byte first).

    Raises:
        ValueError: the payload is empty or longer than :data:`MAX_PAYLOAD` (198) bytes, which
            the firmware rejects (the byte count must stay <= 200).
    """
    n = len(payload)
    if n == 0:
        raise ValueError("a P2OS payload needs at least the command/type byte")
    if n > MAX_PAYLOAD:
        raise ValueError(
            f"P2OS payload of {n} bytes exceeds the protocol limit of {MAX_PAYLOAD} "
            f"(byte count {n + 2} > {MAX_BYTE_COUNT})"
        )
    return HEADER + bytes((n + 2,)) + bytes(payload) + checksum(payload).to_bytes(2, "big")


def encode_int_arg(value: int) -> bytes:
    """Sign-and-magnitude integer argument: ``3B lo hi`` (>= 0) or ``1B lo hi`` (< 0).

    The value is clamped to +-32767, the range both the firmware and MobileSim decode safely.
    """
    v = max(-INT_ARG_LIMIT, min(INT_ARG_LIMIT, int(value)))
    return bytes((ARG_NEGINT if v < 0 else ARG_INT,)) + abs(v).to_bytes(2, "little")


def encode_str_arg(data: bytes | str) -> bytes:
    """Byte-block argument: ``2B len bytes`` (str is sent as Latin-1, no terminator)."""
    raw = data.encode("latin-1") if isinstance(data, str) else bytes(data)
    if len(raw) > 255:
        raise ValueError(f"a P2OS string argument holds at most 255 bytes, got {len(raw)}")
    return bytes((ARG_STR, len(raw))) + raw


def command(number: int, arg: int | bytes | str | None = None) -> bytes:
    """A complete host-to-robot packet for command ``number``.

    Args:
        number: command number 0-255 (see :class:`Cmd`).
        arg: None for a bare command; an int for the 0x3B/0x1B sign-and-magnitude form (clamped
            to +-32767); bytes or str for a 0x2B length-prefixed block (TTY2/TTY3 carry the PTZ
            camera's bytes to the AUX ports this way).

    Raises:
        ValueError: the number is out of range or the packet would exceed the size limit.
    """
    if not 0 <= number <= 255:
        raise ValueError(f"P2OS command number must be 0-255, got {number}")
    if arg is None:
        body = b""
    elif isinstance(arg, int):
        body = encode_int_arg(arg)
    elif isinstance(arg, (bytes, bytearray, memoryview, str)):
        body = encode_str_arg(bytes(arg) if not isinstance(arg, str) else arg)
    else:
        raise TypeError(f"P2OS argument must be int, bytes, str or None, not {type(arg).__name__}")
    return build_packet(bytes((number,)) + body)


VEL2_LIMIT = 127


def vel2(left: int, right: int) -> bytes:
    """VEL2 packet: independent wheel speeds in Vel2Divisor units (20 mm/s on a 2DX).

    Each wheel is clamped to +-127 and sent as a raw signed byte after 0x3B, right wheel first
    (Player's encoding; the firmware reads the word ``left << 8 | right``).
    """
    lo = max(-VEL2_LIMIT, min(VEL2_LIMIT, int(left)))
    ri = max(-VEL2_LIMIT, min(VEL2_LIMIT, int(right)))
    return build_packet(bytes((Cmd.VEL2, ARG_INT, ri & 0xFF, lo & 0xFF)))


@dataclass(frozen=True, slots=True)
class Command:
    """A decoded host-to-robot command (what the robot side sees).

    ``value`` is the signed integer argument (sign and magnitude applied) when the type byte is
    0x3B/0x1B; ``data`` the byte block for 0x2B; ``raw`` every byte after the command number,
    for commands with their own layout (SETO with three ints, SIM_SET_POSE).
    """

    number: int
    arg_type: int | None = None
    value: int | None = None
    data: bytes = b""
    raw: bytes = b""


def decode_command(payload: bytes) -> Command:
    """Decode a command payload leniently: short arguments give ``value=None``, never an error.

    Raises:
        P2osDecodeError: the payload is empty.
    """
    if not payload:
        raise P2osDecodeError("empty command payload")
    number, raw = payload[0], bytes(payload[1:])
    if not raw:
        return Command(number)
    arg_type = raw[0]
    if arg_type in (ARG_INT, ARG_NEGINT):
        value = None
        if len(raw) >= 3:
            magnitude = raw[1] | (raw[2] << 8)
            value = -magnitude if arg_type == ARG_NEGINT else magnitude
        return Command(number, arg_type, value, b"", raw)
    if arg_type == ARG_STR:
        length = raw[1] if len(raw) > 1 else 0
        return Command(number, arg_type, None, raw[2 : 2 + length], raw)
    return Command(number, arg_type, None, b"", raw)


def _s8(b: int) -> int:
    return b - 256 if b > 127 else b


def vel2_units(cmd: Command) -> tuple[int, int]:
    """(left, right) wheel speeds in Vel2Divisor units from a VEL2 command, in either encoding.

    Player sends ``3B right left`` with raw signed bytes; ARIA treats ``left << 8 | right`` as a
    signed short and sends a negative word as 0x1B plus its magnitude. Both give the same word.
    """
    if cmd.value is None:
        raise P2osDecodeError("VEL2 needs an integer argument")
    word = cmd.value & 0xFFFF
    return _s8(word >> 8), _s8(word & 0xFF)


# --------------------------------------------------------------------------------------------
# Stream reassembly
# --------------------------------------------------------------------------------------------


class PacketReader:
    """Reassembles packets from an arbitrary byte stream (either direction).

    Hunts for ``FA FB`` byte by byte, rejects byte counts outside 3..200 and bad checksums
    (counting each) and resumes hunting one byte after the rejected header, so a valid packet
    that starts inside a corrupt one is still found. Never raises; holds at most one partial
    packet between calls.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.packets = 0
        self.bad_length = 0
        self.bad_checksum = 0
        self.dropped_bytes = 0

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a packet (never more than one packet)."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial packet (after a reconnect)."""
        self._buf.clear()

    def feed(self, data: bytes) -> list[bytes]:
        """Add received bytes; return each complete valid payload (type byte first, no checksum)."""
        buf = self._buf
        buf += data
        out: list[bytes] = []
        i, n = 0, len(buf)
        while True:
            j = buf.find(HEADER, i)
            if j < 0:
                keep = n - 1 if n > i and buf[-1] == HEADER[0] else n
                self.dropped_bytes += keep - i
                i = keep
                break
            self.dropped_bytes += j - i
            i = j
            if n - i < 3:
                break
            count = buf[i + 2]
            if count < MIN_BYTE_COUNT or count > MAX_BYTE_COUNT:
                self.bad_length += 1
                self.dropped_bytes += 1
                i += 1
                continue
            end = i + 3 + count
            if end > n:
                break
            payload = bytes(buf[i + 3 : end - 2])
            if checksum(payload) != ((buf[end - 2] << 8) | buf[end - 1]):
                self.bad_checksum += 1
                self.dropped_bytes += 1
                i += 1
                continue
            out.append(payload)
            self.packets += 1
            i = end
        del buf[:i]
        return out


# --------------------------------------------------------------------------------------------
# Field reading/writing helpers
# --------------------------------------------------------------------------------------------

_FMT = {"u8": "<B", "s8": "<b", "u16": "<H", "s16": "<h", "u32": "<I", "s32": "<i"}


class _Cursor:
    """Sequential little-endian reader over a payload; raises P2osDecodeError on underrun."""

    def __init__(self, data: bytes, start: int = 0) -> None:
        self._data = data
        self.pos = start

    @property
    def remaining(self) -> int:
        return len(self._data) - self.pos

    def read(self, kind: str) -> int | str:
        if kind == "str":
            return self.cstr()
        fmt = _FMT[kind]
        size = struct.calcsize(fmt)
        if self.remaining < size:
            raise P2osDecodeError(f"payload ends inside a {kind} field at offset {self.pos}")
        (value,) = struct.unpack_from(fmt, self._data, self.pos)
        self.pos += size
        return int(value)

    def int_(self, kind: str) -> int:
        v = self.read(kind)
        assert isinstance(v, int)
        return v

    def cstr(self) -> str:
        """A NUL-terminated string; a missing terminator ends the string at the payload's end."""
        end = self._data.find(b"\0", self.pos)
        stop = len(self._data) if end < 0 else end
        text = self._data[self.pos : stop].decode("latin-1")
        self.pos = len(self._data) if end < 0 else end + 1
        return text


def _pack(kind: str, value: int | str) -> bytes:
    if kind == "str":
        return str(value).encode("latin-1") + b"\0"
    assert isinstance(value, int)
    return struct.pack(_FMT[kind], value)


def _size(kind: str) -> int:
    return struct.calcsize(_FMT[kind])


# --------------------------------------------------------------------------------------------
# Robot parameters and the handshake
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RobotParams:
    """Firmware unit conversions for one robot model (defaults: Pioneer 2DX, ARIA ``p2dx.p``)."""

    dist_conv_mm: float = 0.84
    """mm per SIP position unit (p2de would be 0.969)."""
    angle_conv_rad: float = 2.0 * math.pi / 4096.0
    vel_conv_mmps: float = 1.0
    range_conv_mm: float = 0.268
    diff_conv_rad_per_mm: float = 0.0056
    """rad/s of turn per mm/s of half the wheel speed difference."""
    vel2_div_mmps: float = 20.0


P2DX = RobotParams()


@dataclass(frozen=True, slots=True)
class RobotIdentity:
    """The SYNC2 reply: robot name (user-set), class (``Pioneer``) and subclass (``p2dx``)."""

    name: str
    robot_class: str
    subclass: str


def encode_sync2(name: str, robot_class: str, subclass: str) -> bytes:
    """SYNC2 reply payload: type 2 and three NUL-terminated strings."""
    return bytes((PacketType.SYNC2,)) + b"".join(
        _pack("str", s) for s in (name, robot_class, subclass)
    )


def decode_sync2(payload: bytes) -> RobotIdentity:
    """Decode a SYNC2 reply; missing strings come back empty (some peers send fewer)."""
    if not payload or payload[0] != PacketType.SYNC2:
        raise P2osDecodeError("not a SYNC2 reply")
    c = _Cursor(payload, 1)
    parts = [c.cstr() if c.remaining > 0 else "" for _ in range(3)]
    return RobotIdentity(*parts)


# --------------------------------------------------------------------------------------------
# Standard SIP
# --------------------------------------------------------------------------------------------

_SIP_TAIL: tuple[tuple[str, str], ...] = (
    ("grip_state", "u8"),
    ("anport", "u8"),
    ("analog_raw", "u8"),
    ("digin", "u8"),
    ("digout", "u8"),
    ("battery_x10", "u16"),
    ("charge_state", "u8"),
    ("rot_vel_x10", "s16"),
    ("fault_flags", "u16"),
    ("lat_vel_raw", "s16"),
    ("temperature_c", "s8"),
    ("state_of_charge", "u8"),
    ("uc_time_ms", "u32"),
    ("flags3", "u32"),
)


@dataclass(frozen=True, slots=True)
class Sip:
    """A standard Server Information Packet, raw fields plus SI views.

    Raw fields keep the firmware's integers so encoding is exact; the properties convert with
    ``params``. Tail fields after the sonar readings are None when the robot did not send them
    (a stock 2DX ends after ``digout``, MobileSim sends up to ``state_of_charge``); when encoding,
    the tail stops at the first None.
    """

    packet_type: int = PacketType.SIP_STOPPED
    x_raw: int = 0
    """X position, 15 valid bits of DistConv units (wraps at 32768)."""
    y_raw: int = 0
    theta_raw: int = 0
    """Heading in AngleConv units (4096 per turn), signed."""
    left_raw: int = 0
    """Left wheel speed in VelConv units (mm/s on a 2DX)."""
    right_raw: int = 0
    battery_dv: int = 0
    """Battery voltage in decivolts."""
    stall_bumpers: int = 0
    """Bit 0 left stall, bits 1-7 rear bumpers, bit 8 right stall, bits 9-15 front bumpers."""
    control_raw: int = 0
    flags: int = 0
    """Bit 0 motors enabled, bits 1-4 sonar arrays on, bit 5 e-stop pressed."""
    compass_raw: int = 0
    sonars: tuple[tuple[int, int], ...] = ()
    """New sonar readings as (sonar number, range in RangeConv units)."""
    grip_state: int | None = None
    anport: int | None = None
    analog_raw: int | None = None
    digin: int | None = None
    digout: int | None = None
    battery_x10: int | None = None
    """Battery voltage in decivolts, 16-bit (newer firmware and MobileSim)."""
    charge_state: int | None = None
    rot_vel_x10: int | None = None
    """Rotational velocity in 0.1 deg/s (newer firmware and MobileSim)."""
    fault_flags: int | None = None
    lat_vel_raw: int | None = None
    temperature_c: int | None = None
    state_of_charge: int | None = None
    uc_time_ms: int | None = None
    flags3: int | None = None
    params: RobotParams = field(default=P2DX, compare=False, repr=False)

    @property
    def moving(self) -> bool:
        return self.packet_type == PacketType.SIP_MOVING

    @property
    def theta_rad(self) -> float:
        """Heading in rad, wrapped to [-pi, pi)."""
        return wrap_angle(self.theta_raw * self.params.angle_conv_rad)

    @property
    def left_mps(self) -> float:
        return self.left_raw * self.params.vel_conv_mmps / 1000.0

    @property
    def right_mps(self) -> float:
        return self.right_raw * self.params.vel_conv_mmps / 1000.0

    @property
    def v_mps(self) -> float:
        """Forward speed: the mean of the wheel speeds."""
        return 0.5 * (self.left_mps + self.right_mps)

    @property
    def w_radps(self) -> float:
        """Turn rate, CCW positive: the firmware's ROTVEL if sent, else from the wheel speeds."""
        if self.rot_vel_x10 is not None:
            return math.radians(self.rot_vel_x10 / 10.0)
        half_diff_mmps = 0.5 * (self.right_raw - self.left_raw) * self.params.vel_conv_mmps
        return half_diff_mmps * self.params.diff_conv_rad_per_mm

    @property
    def battery_v(self) -> float:
        """Battery voltage in V (the 16-bit field when present)."""
        dv = self.battery_x10 if self.battery_x10 is not None else self.battery_dv
        return dv / 10.0

    @property
    def stall_left(self) -> bool:
        return bool(self.stall_bumpers & 0x0001)

    @property
    def stall_right(self) -> bool:
        return bool(self.stall_bumpers & 0x0100)

    @property
    def rear_bumpers(self) -> int:
        return (self.stall_bumpers >> 1) & 0x7F

    @property
    def front_bumpers(self) -> int:
        return (self.stall_bumpers >> 9) & 0x7F

    @property
    def motors_enabled(self) -> bool:
        return bool(self.flags & 0x01)

    @property
    def sonar_arrays(self) -> int:
        return (self.flags >> 1) & 0x0F

    @property
    def estop_pressed(self) -> bool:
        return bool(self.flags & 0x20)

    @property
    def compass_deg(self) -> int:
        """Compass heading in degrees (ARIA's rule: raw * 2)."""
        return self.compass_raw * 2

    @property
    def control_minus_heading_rad(self) -> float:
        """Heading servo set-point relative to the current heading (ARIA's reading of CONTROL)."""
        return wrap_angle((self.control_raw - self.theta_raw) * self.params.angle_conv_rad)

    @property
    def sonar_m(self) -> dict[int, float]:
        """Sonar number -> range in m for the readings in this SIP."""
        conv = self.params.range_conv_mm / 1000.0
        return {index: raw * conv for index, raw in self.sonars}

    @property
    def analog_v(self) -> float | None:
        """The selected analog port in V (0-255 maps to 0-5 V)."""
        return None if self.analog_raw is None else self.analog_raw * 5.0 / 255.0


def decode_sip(payload: bytes, params: RobotParams = P2DX) -> Sip:
    """Decode a standard SIP payload (type 0x30-0x3F); trailing unknown bytes are ignored.

    Raises:
        P2osDecodeError: wrong type byte or a payload cut inside the fixed part or the sonars.
    """
    if not payload or not is_sip_type(payload[0]):
        raise P2osDecodeError("not a standard SIP")
    c = _Cursor(payload, 1)
    x = c.int_("u16") & 0x7FFF
    y = c.int_("u16") & 0x7FFF
    theta = c.int_("s16")
    left = c.int_("s16")
    right = c.int_("s16")
    battery = c.int_("u8")
    stall = c.int_("u16")
    control = c.int_("s16")
    flags = c.int_("u16")
    compass = c.int_("u8")
    count = c.int_("u8")
    sonars = tuple((c.int_("u8"), c.int_("u16")) for _ in range(count))
    tail: dict[str, int] = {}
    for name, kind in _SIP_TAIL:
        if c.remaining < _size(kind):
            break
        tail[name] = c.int_(kind)
    return Sip(
        payload[0],
        x,
        y,
        theta,
        left,
        right,
        battery,
        stall,
        control,
        flags,
        compass,
        sonars,
        params=params,
        **tail,
    )


def encode_sip(sip: Sip) -> bytes:
    """SIP payload for the robot side (positions are sent as 16-bit accumulators)."""
    parts = [
        bytes((sip.packet_type & 0xFF,)),
        struct.pack(
            "<HHhhhBHhHBB",
            sip.x_raw & 0xFFFF,
            sip.y_raw & 0xFFFF,
            sip.theta_raw,
            sip.left_raw,
            sip.right_raw,
            sip.battery_dv,
            sip.stall_bumpers,
            sip.control_raw,
            sip.flags,
            sip.compass_raw,
            len(sip.sonars),
        ),
    ]
    parts.extend(struct.pack("<BH", index, raw) for index, raw in sip.sonars)
    for name, kind in _SIP_TAIL:
        value = getattr(sip, name)
        if value is None:
            break
        parts.append(_pack(kind, value))
    return b"".join(parts)


class SipOdometry:
    """Integrates successive SIP positions into a continuous odometric pose (SI units).

    X/Y are 15-bit counters: each SIP's delta is unwrapped modulo 32768 (ARIA's rule; real
    motion is < 262 units per 100 ms cycle), converted with DistConvFactor and accumulated;
    deltas longer than ``max_step_m`` are discarded as glitches. Heading is the firmware's
    absolute THPOS. The first SIP sets the absolute firmware pose (ARIA semantics); after
    :meth:`rebase` (a new session whose counters restarted) the next SIP is mapped onto the pose
    reached so far, so the odometric frame stays continuous across reconnects.
    """

    def __init__(self, params: RobotParams = P2DX, max_step_m: float = 1.0) -> None:
        self._params = params
        self._max_step_mm = max_step_m * 1000.0
        self._last_raw: tuple[int, int] | None = None
        self._fw_x_mm = 0.0
        self._fw_y_mm = 0.0
        self._offset = Pose2(0.0, 0.0, 0.0)
        self._pose: Pose2 | None = None
        self.rejected_steps = 0

    @property
    def pose(self) -> Pose2 | None:
        """The latest integrated pose, None before the first SIP."""
        return self._pose

    def rebase(self) -> None:
        """Make the next SIP continue from the current pose (the firmware counters restarted)."""
        self._last_raw = None

    def update(self, sip: Sip) -> tuple[float, float, float]:
        """Fold one SIP in; return (x_m, y_m, theta_rad) in the odometric frame."""
        dist = self._params.dist_conv_mm
        theta_fw = sip.theta_raw * self._params.angle_conv_rad
        if self._last_raw is None:
            self._fw_x_mm = sip.x_raw * dist
            self._fw_y_mm = sip.y_raw * dist
            if self._pose is not None:
                firmware = Pose2(self._fw_x_mm / 1000.0, self._fw_y_mm / 1000.0, theta_fw)
                self._offset = self._pose.compose(firmware.inverse())
        else:
            dx = _wrap15(sip.x_raw - self._last_raw[0]) * dist
            dy = _wrap15(sip.y_raw - self._last_raw[1]) * dist
            if math.hypot(dx, dy) <= self._max_step_mm:
                self._fw_x_mm += dx
                self._fw_y_mm += dy
            else:
                self.rejected_steps += 1
                log.warning("discarding an odometry step of %.0f mm", math.hypot(dx, dy))
        self._last_raw = (sip.x_raw, sip.y_raw)
        pose = self._offset.compose(Pose2(self._fw_x_mm / 1000.0, self._fw_y_mm / 1000.0, theta_fw))
        self._pose = pose
        return pose.x_m, pose.y_m, pose.theta_rad


def _wrap15(d: int) -> int:
    """A 15-bit counter difference mapped to [-16384, 16384)."""
    return ((d + 16384) % 32768) - 16384


# --------------------------------------------------------------------------------------------
# CONFIG packet
# --------------------------------------------------------------------------------------------

_CONFIG_FIELDS: tuple[tuple[str, str, int | str], ...] = (
    ("robot_type", "str", "Pioneer"),
    ("subtype", "str", "p2dx"),
    ("serial", "str", "SIM"),
    ("four_mots", "u8", 0),
    ("rot_vel_top", "u16", 9999),
    ("trans_vel_top", "u16", 9999),
    ("rot_accel_top", "u16", 9999),
    ("trans_accel_top", "u16", 9999),
    ("pwm_max", "u16", 400),
    ("name", "str", "MobileSim"),
    ("sip_cycle_ms", "u8", 100),
    ("host_baud", "u8", 0),
    ("aux1_baud", "u8", 0),
    ("gripper", "u16", 0),
    ("front_sonar", "u16", 1),
    ("rear_sonar", "u8", 1),
    ("low_battery_dv", "u16", 0),
    ("rev_count", "u16", 0),
    ("watchdog_ms", "u16", 2000),
    ("normal_mpacs", "u8", 0),
    ("stall_val", "u16", 0),
    ("stall_count", "u16", 0),
    ("joy_vel", "u16", 0),
    ("joy_rot_vel", "u16", 0),
    ("rot_vel_max", "u16", 150),
    ("trans_vel_max", "u16", 3000),
    ("rot_accel", "u16", 100),
    ("rot_decel", "u16", 100),
    ("rot_kp", "u16", 0),
    ("rot_kv", "u16", 0),
    ("rot_ki", "u16", 0),
    ("trans_accel", "u16", 300),
    ("trans_decel", "u16", 300),
    ("trans_kp", "u16", 0),
    ("trans_kv", "u16", 0),
    ("trans_ki", "u16", 0),
    ("front_bumps", "u8", 0),
    ("rear_bumps", "u8", 0),
    ("charger", "u8", 0),
    ("sonar_cycle_ms", "u8", 0),
    ("baud_reset", "u8", 2),
    ("gyro_type", "u8", 0),
    ("drift_factor", "s16", 0),
    ("aux2_baud", "u8", 0),
    ("aux3_baud", "u8", 0),
    ("ticks_per_mm", "u16", 0),
    ("shutdown_voltage", "u16", 0),
    ("firmware_version", "str", "S.0"),
    ("gyro_cw", "u16", 0),
    ("gyro_ccw", "u16", 0),
    ("kinematics_delay", "u8", 0),
    ("lat_vel_top", "u16", 9999),
    ("lat_accel_top", "u16", 9999),
    ("lat_vel_max", "u16", 0),
    ("lat_accel", "u16", 0),
    ("lat_decel", "u16", 0),
    ("charge_threshold", "u16", 0),
)
CONFIG_FIELD_NAMES = tuple(name for name, _, _ in _CONFIG_FIELDS)


@dataclass(frozen=True, slots=True)
class RobotConfig:
    """A CONFIG packet (type 0x20): every field present, in firmware order, by name.

    Old firmware ends early; absent fields are simply missing from ``values``. Speeds are in the
    firmware's mm/s and deg/s as sent; the watchdog in ms.
    """

    values: Mapping[str, int | str]

    def get(self, name: str) -> int | str | None:
        return self.values.get(name)

    @property
    def name(self) -> str | None:
        v = self.values.get("name")
        return v if isinstance(v, str) else None

    @property
    def subtype(self) -> str | None:
        v = self.values.get("subtype")
        return v if isinstance(v, str) else None

    @property
    def watchdog_s(self) -> float | None:
        """The firmware watchdog period in s."""
        v = self.values.get("watchdog_ms")
        return v / 1000.0 if isinstance(v, int) else None

    @property
    def sip_cycle_s(self) -> float | None:
        v = self.values.get("sip_cycle_ms")
        return v / 1000.0 if isinstance(v, int) else None


def encode_config(values: Mapping[str, int | str] | None = None, **overrides: int | str) -> bytes:
    """CONFIG payload: MobileSim's p2dx defaults, updated from ``values`` and ``overrides``."""
    merged: dict[str, int | str] = {name: default for name, _, default in _CONFIG_FIELDS}
    for source in (values or {}, overrides):
        for key, value in source.items():
            if key not in merged:
                raise ValueError(f"unknown CONFIG field {key!r}")
            merged[key] = value
    body = b"".join(_pack(kind, merged[name]) for name, kind, _ in _CONFIG_FIELDS)
    return bytes((PacketType.CONFIG,)) + body


def decode_config(payload: bytes) -> RobotConfig:
    """Decode a CONFIG packet field by field, stopping where an older firmware's packet ends."""
    if not payload or payload[0] != PacketType.CONFIG:
        raise P2osDecodeError("not a CONFIG packet")
    c = _Cursor(payload, 1)
    values: dict[str, int | str] = {}
    for name, kind, _ in _CONFIG_FIELDS:
        if c.remaining <= 0 or (kind != "str" and c.remaining < _size(kind)):
            break
        values[name] = c.read(kind)
    return RobotConfig(MappingProxyType(values))


# --------------------------------------------------------------------------------------------
# SERAUX (AUX serial pass-through, the PTZ camera's answers)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SerAux:
    """Bytes the firmware read from an AUX serial port (1 = AUX1, type 0xB0; 2 = AUX2, 0xB8)."""

    aux: int
    data: bytes


def encode_seraux(data: bytes, aux: int = 1) -> bytes:
    """SERAUX payload carrying ``data`` from AUX port ``aux`` (1 or 2)."""
    kind = {1: PacketType.SERAUX, 2: PacketType.SERAUX2}[aux]
    return bytes((kind,)) + bytes(data)


def decode_seraux(payload: bytes) -> SerAux:
    if not payload or payload[0] not in (PacketType.SERAUX, PacketType.SERAUX2):
        raise P2osDecodeError("not a SERAUX packet")
    return SerAux(1 if payload[0] == PacketType.SERAUX else 2, bytes(payload[1:]))


# --------------------------------------------------------------------------------------------
# MobileSim extensions: simulated laser (0x60 / 0x61) and SIMSTAT (0x62)
# --------------------------------------------------------------------------------------------

SIM_LASER_PER_PACKET = 32
"""MobileSim sends at most 32 readings per laser packet."""


@dataclass(frozen=True, slots=True)
class SimLaserChunk:
    """One MobileSim laser packet: readings ``first .. first+len-1`` of a ``total``-beam scan.

    ``pose_mm_deg`` (0x60 only) is the robot's odometry pose in plain mm and degrees;
    ``reflectance``, ``laser_index`` and ``flags`` (bit 0: teleported) only come with 0x61.
    """

    extended: bool
    total: int
    first: int
    ranges_mm: tuple[int, ...]
    pose_mm_deg: tuple[int, int, int] | None = None
    reflectance: tuple[int, ...] | None = None
    laser_index: int | None = None
    flags: int | None = None


def _int16(v: int) -> int:
    return ((int(v) + 32768) % 65536) - 32768


def encode_sim_laser(
    ranges_mm: Sequence[int],
    *,
    extended: bool = False,
    pose_mm_deg: tuple[int, int, int] = (0, 0, 0),
    reflectance: Sequence[int] | None = None,
    laser_index: int = 0,
    flags: int = 0,
) -> list[bytes]:
    """Payloads of one full scan as MobileSim sends it (32 readings per packet, 0x60 or 0x61)."""
    total = len(ranges_mm)
    clipped = [max(0, min(0xFFFF, int(r))) for r in ranges_mm]
    refl = [0] * total if reflectance is None else [int(v) & 0xFF for v in reflectance]
    out: list[bytes] = []
    first = 0
    while True:
        chunk = clipped[first : first + SIM_LASER_PER_PACKET]
        head = struct.pack("<HHB", total, first, len(chunk))
        if extended:
            body = b"".join(
                struct.pack("<HBBB", r, refl[first + k], 0, 0) for k, r in enumerate(chunk)
            )
            out.append(
                bytes((PacketType.SIM_LASER_EXT,)) + head + body + bytes((laser_index, flags))
            )
        else:
            pose = struct.pack("<hhh", *(_int16(v) for v in pose_mm_deg))
            body = struct.pack(f"<{len(chunk)}H", *chunk)
            out.append(bytes((PacketType.SIM_LASER,)) + pose + head + body)
        first += len(chunk)
        if first >= total:
            return out


def decode_sim_laser(payload: bytes) -> SimLaserChunk:
    """Decode a MobileSim laser packet (0x60 plain, 0x61 extended)."""
    if not payload or payload[0] not in (PacketType.SIM_LASER, PacketType.SIM_LASER_EXT):
        raise P2osDecodeError("not a MobileSim laser packet")
    extended = payload[0] == PacketType.SIM_LASER_EXT
    c = _Cursor(payload, 1)
    pose = None
    if not extended:
        pose = (c.int_("s16"), c.int_("s16"), c.int_("s16"))
    total, first, n = c.int_("u16"), c.int_("u16"), c.int_("u8")
    if not extended:
        ranges = tuple(c.int_("u16") for _ in range(n))
        return SimLaserChunk(False, total, first, ranges, pose_mm_deg=pose)
    ranges_l: list[int] = []
    refl: list[int] = []
    for _ in range(n):
        ranges_l.append(c.int_("u16"))
        refl.append(c.int_("u8"))
        c.int_("u8")
        c.int_("u8")
    index = c.int_("u8") if c.remaining >= 1 else None
    flags = c.int_("u8") if c.remaining >= 1 else None
    return SimLaserChunk(True, total, first, tuple(ranges_l), None, tuple(refl), index, flags)


@dataclass(frozen=True, slots=True)
class SimStat:
    """MobileSim's SIMSTAT packet (0x62): simulator timing and the robot's true pose.

    Positions in mm, heading in whole degrees (not normalised), GPS fields scaled as on the
    wire (lat/lon x 1e7, altitude cm, DOP x 100, -1 = no GPS).
    """

    true_x_mm: int = 0
    true_y_mm: int = 0
    true_th_deg: int = 0
    true_z_mm: int = 0
    flags: int = 0
    sim_interval_ms: int = 100
    real_interval_ms: int = 100
    last_interval_ms: int = 100
    lat_e7: int = 0
    lon_e7: int = 0
    alt_cm: int = 0
    dop_x100: int = -1
    odom_err_x: int = 0
    odom_err_y: int = 0
    odom_err_th: int = 0
    text1: str = ""
    text2: str = ""

    @property
    def truth(self) -> Pose2:
        """The true pose in SI units, heading wrapped to [-pi, pi)."""
        return Pose2(
            self.true_x_mm / 1000.0,
            self.true_y_mm / 1000.0,
            wrap_angle(math.radians(self.true_th_deg)),
        )


_SIMSTAT_INTS = "<IHHHiiiiiiiiiii"


def encode_simstat(stat: SimStat) -> bytes:
    """SIMSTAT payload: two strings, flags, three intervals, then eleven int32 fields."""
    return (
        bytes((PacketType.SIM_STAT,))
        + _pack("str", stat.text1)
        + _pack("str", stat.text2)
        + struct.pack(
            _SIMSTAT_INTS,
            stat.flags,
            stat.sim_interval_ms,
            stat.real_interval_ms,
            stat.last_interval_ms,
            stat.true_x_mm,
            stat.true_y_mm,
            stat.true_z_mm,
            stat.true_th_deg,
            stat.lat_e7,
            stat.lon_e7,
            stat.alt_cm,
            stat.dop_x100,
            stat.odom_err_x,
            stat.odom_err_y,
            stat.odom_err_th,
        )
    )


def decode_simstat(payload: bytes) -> SimStat:
    if not payload or payload[0] != PacketType.SIM_STAT:
        raise P2osDecodeError("not a SIMSTAT packet")
    c = _Cursor(payload, 1)
    text1, text2 = c.cstr(), c.cstr()
    if c.remaining < struct.calcsize(_SIMSTAT_INTS):
        raise P2osDecodeError("SIMSTAT packet too short")
    (flags, sim_i, real_i, last_i, x, y, z, th, lat, lon, alt, dop, ex, ey, eth) = (
        struct.unpack_from(_SIMSTAT_INTS, payload, c.pos)
    )
    return SimStat(
        x, y, th, z, flags, sim_i, real_i, last_i, lat, lon, alt, dop, ex, ey, eth, text1, text2
    )


def wheel_units(v_mps: float, w_radps: float, params: RobotParams = P2DX) -> tuple[int, int]:
    """(left, right) VEL2 units for a forward speed and turn rate (not yet clamped)."""
    half_diff_mmps = w_radps / params.diff_conv_rad_per_mm
    v_mmps = v_mps * 1000.0
    return (
        round((v_mmps - half_diff_mmps) / params.vel2_div_mmps),
        round((v_mmps + half_diff_mmps) / params.vel2_div_mmps),
    )


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------

PacketHandler = Callable[[bytes, float], None]
"""Called from the reader thread with (payload, receive time in the connection's clock)."""

_ZERO_VELOCITY = command(Cmd.VEL, 0) + command(Cmd.RVEL, 0)


@dataclass(frozen=True, slots=True)
class P2osConfig:
    """How to reach and drive one P2OS base. Times in s, speeds in SI units."""

    url: str
    """pyserial URL: ``/dev/ttyUSB0``, ``socket://127.0.0.1:8101`` or ``loop://``."""
    baud: int = 9600
    """Host port speed; a P2OS boots at 9600 (ignored over TCP)."""
    max_v_mps: float = 0.75
    """Forward speed clamp; MobileSim's p2dx model tops out at 0.75 m/s."""
    max_w_radps: float = math.radians(100.0)
    """Turn rate clamp; the p2dx model's limit is about 100 deg/s."""
    use_vel2: bool = False
    """Drive with per-wheel VEL2 (20 mm/s steps) instead of VEL + RVEL (1 mm/s, 1 deg/s)."""
    keepalive_s: float = 0.25
    """Longest silence towards the robot; PULSE fills gaps. Must stay well under the 2 s
    firmware watchdog (project rule: <= 0.5 s, never 1 s)."""
    command_timeout_s: float | None = 1.0
    """Deadman: a non-zero velocity not refreshed by the caller for this long is replaced by
    zero, so a stalled control loop stops the robot even though keep-alives continue."""
    min_command_interval_s: float = 0.05
    """Velocity updates closer than this are coalesced (a 9600 baud link carries ~50/s)."""
    link_timeout_s: float = 1.0
    """No valid packet for this long means the link is lost (SIPs come every 100 ms)."""
    sync_timeout_s: float = 1.0
    """Wait for each SYNC echo before restarting the handshake at SYNC0."""
    sync_attempts: int = 4
    reconnect_min_s: float = 0.25
    """First reconnect back-off; doubles per failure up to ``reconnect_max_s``."""
    reconnect_max_s: float = 5.0
    enable_sonar: bool = False
    """Sonar costs ~48 SIP bytes per cycle, too much for 9600 baud together with the rest."""
    sim_truth: bool = False
    """Ask a simulator (MobileSim, the emulator) for SIMSTAT every cycle and fill
    ``Odometry.truth``; each reading is held until its cycle's SIMSTAT (or the next SIP)
    arrives. Real robots ignore the request."""
    trans_accel_mmps2: int | None = None
    trans_decel_mmps2: int | None = None
    rot_accel_degps2: int | None = None
    rot_decel_degps2: int | None = None
    queue_size: int = 256
    """Odometry readings kept for poll(); the oldest are dropped when the caller lags."""
    params: RobotParams = P2DX

    def __post_init__(self) -> None:
        if not 0.0 < self.keepalive_s <= 0.5:
            raise ValueError("keepalive_s must be in (0, 0.5] to stay inside the firmware watchdog")
        if self.max_v_mps <= 0.0 or self.max_w_radps <= 0.0:
            raise ValueError("velocity limits must be positive")
        if not 0.0 < self.reconnect_min_s <= self.reconnect_max_s:
            raise ValueError("need 0 < reconnect_min_s <= reconnect_max_s")
        if self.link_timeout_s <= 0.0 or self.sync_timeout_s <= 0.0 or self.sync_attempts < 1:
            raise ValueError("link/sync timeouts must be positive and sync_attempts >= 1")
        if self.queue_size < 1:
            raise ValueError("queue_size must be >= 1")

    @property
    def poll_s(self) -> float:
        """Reader-thread wake-up period: also the granularity of keep-alive and deadman."""
        return min(0.05, self.keepalive_s / 4.0)


class _LinkLost(Exception):
    """Internal: the session with the robot ended."""


class _Stopped(Exception):
    """Internal: close() was called while connecting."""


def _explain_open_error(url: str, exc: BaseException) -> DriverError:
    """Map a pyserial open failure to the driver's typed errors with a hint how to fix it."""
    codes: set[int] = set()
    e: BaseException | None = exc
    while e is not None:
        if isinstance(e, OSError) and isinstance(e.errno, int):
            codes.add(e.errno)
        e = e.__cause__ or e.__context__
    if codes & {errno.ENOENT, errno.ENODEV, errno.ENXIO}:
        return DeviceNotFound(
            f"serial port {url} not found: check the cable or USB adapter and the device name "
            f"(ls /dev/ttyUSB* /dev/ttyS*); original error: {exc}"
        )
    if codes & {errno.EACCES, errno.EPERM}:
        return PermissionDeniedOnPort(
            f"permission denied opening {url}: add this user to the 'dialout' group "
            f"(sudo usermod -aG dialout $USER, then log in again); original error: {exc}"
        )
    if errno.ECONNREFUSED in codes or "Connection refused" in str(exc):
        return DeviceNotFound(
            f"nothing is listening at {url}: start MobileSim or the P2OS emulator, or check the "
            f"host and port (MobileSim's first robot is on 8101)"
        )
    if codes & {errno.EBUSY, errno.EAGAIN} or "lock" in str(exc).lower():
        return DriverError(f"{url} is in use by another program (only one client per robot)")
    return DriverError(f"cannot open {url}: {exc}")


class P2osConnection:
    """One session with a P2OS robot: port, handshake, reader thread, keep-alive, reconnect.

    Views (:class:`P2osBase`, :class:`MobileSimLaser`, a PTZ camera on AUX) register packet
    handlers, session hooks (re-run after every reconnect) and tick hooks (run by the reader
    thread every ``config.poll_s``). Constructing a connection does no I/O; :meth:`connect`
    opens the port and raises typed errors. On link loss the robot is told to stop, the port is
    closed and reopened with exponential back-off; each new session re-enables the motors.
    :meth:`close` zeroes the velocity, disables the motors and sends CLOSE.
    """

    def __init__(self, config: P2osConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._lock = threading.RLock()
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._port: serial.SerialBase | None = None
        self._session = False
        self._closed = False
        self._fault: str | None = "not connected"
        self._link_error: str | None = None
        self._reader = PacketReader()
        self._last_rx = 0.0
        self._last_tx = 0.0
        self._handlers: dict[int, list[PacketHandler]] = {}
        self._session_hooks: list[Callable[[], None]] = []
        self._tick_hooks: list[Callable[[float], None]] = []
        self.identity: RobotIdentity | None = None
        self.robot_config: RobotConfig | None = None
        """The robot's CONFIG packet, requested once per session (arrives asynchronously)."""
        self.latest_sim_stat: SimStat | None = None
        self.reconnects = 0
        self.undecodable = 0

    # -- lifecycle ----------------------------------------------------------------------------

    @property
    def fault(self) -> str | None:
        """None while a session is up, otherwise what is wrong (and that it is being fixed)."""
        return self._fault

    @property
    def is_connected(self) -> bool:
        return self._session

    def now(self) -> float:
        """The connection's clock (s): the time base of stamps, keep-alive and deadman."""
        return self._clock()

    @property
    def reader(self) -> PacketReader:
        """Framing statistics (bad checksums, bad lengths, dropped bytes) of the current port."""
        return self._reader

    def connect(self) -> RobotIdentity:
        """Open the port, handshake, OPEN, ENABLE, wait for the first SIP; start the reader.

        Raises:
            DeviceNotFound: no such serial device, or nothing listens at the TCP address.
            PermissionDeniedOnPort: the device exists but this user may not open it.
            ProtocolError: the peer does not complete the P2OS handshake or sends no SIPs.
            DriverError: anything else that keeps the port from opening.
        """
        with self._lock:
            if self._closed:
                raise DriverError("this P2OS connection was closed; make a new one")
            if self._thread is not None and self.identity is not None:
                return self.identity
            self._stop.clear()
            port = self._open_port()
            try:
                identity = self._establish(port)
            except _Stopped as e:
                self._close_port(port)
                raise DriverError("closed while connecting") from e
            except BaseException:
                self._close_port(port)
                raise
            self._thread = threading.Thread(
                target=self._run, name=f"p2os-{self.config.url}", daemon=True
            )
            self._thread.start()
            atexit.register(self.close)
            return identity

    def close(self) -> None:
        """Zero velocity, disable motors, CLOSE, release the port. Idempotent."""
        self._stop.set()  # first, so a connect() in progress gives up and frees the lock
        with self._lock:
            if self._closed:
                return
            self._closed = True
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0 + self.config.poll_s)
        port = self._port
        if port is not None:
            self._shutdown(port)
        self._session = False
        self._port = None
        self._fault = "closed"
        atexit.unregister(self.close)
        log.info("P2OS connection to %s closed", self.config.url)

    def __enter__(self) -> P2osConnection:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _shutdown(self, port: serial.SerialBase) -> None:
        """Leave the robot safe: zero velocity, motors off, CLOSE; then release the port."""
        if self._session:
            try:
                self._write(port, _ZERO_VELOCITY + command(Cmd.ENABLE, 0) + command(Cmd.CLOSE))
                port.flush()
            except (serial.SerialException, OSError) as e:
                log.warning("could not send the shutdown sequence to %s: %s", self.config.url, e)
        self._session = False
        self._close_port(port)

    # -- registration -------------------------------------------------------------------------

    def subscribe(self, types: Iterable[int], handler: PacketHandler) -> Callable[[], None]:
        """Deliver payloads of the given type bytes to ``handler``; returns an unsubscribe."""
        keys = sorted({_route(t) for t in types})
        with self._lock:
            for k in keys:
                self._handlers.setdefault(k, []).append(handler)

        def unsubscribe() -> None:
            with self._lock:
                for k in keys:
                    if handler in self._handlers.get(k, []):
                        self._handlers[k].remove(handler)

        return unsubscribe

    def on_session(self, hook: Callable[[], None]) -> Callable[[], None]:
        """Run ``hook`` at the start of every session (now, if one is up); returns a remover.

        Hooks run after OPEN and ENABLE and before the session's first packet is dispatched, so
        they can re-send setup commands and reset per-session state.
        """
        with self._lock:
            self._session_hooks.append(hook)
            if self._session:
                hook()

        def remove() -> None:
            with self._lock:
                if hook in self._session_hooks:
                    self._session_hooks.remove(hook)

        return remove

    def on_tick(self, hook: Callable[[float], None]) -> Callable[[], None]:
        """Run ``hook(now)`` from the reader thread every ``config.poll_s`` while connected."""
        with self._lock:
            self._tick_hooks.append(hook)

        def remove() -> None:
            with self._lock:
                if hook in self._tick_hooks:
                    self._tick_hooks.remove(hook)

        return remove

    # -- sending ------------------------------------------------------------------------------

    def send(self, packet: bytes) -> bool:
        """Write complete packet(s); False (never an exception) when there is no session.

        A write failure marks the link lost; the reader thread then reconnects.
        """
        port = self._port
        if port is None or not self._session:
            return False
        try:
            self._write(port, packet)
        except (serial.SerialException, OSError) as e:
            self._link_error = f"write failed: {e}"
            return False
        return True

    def request_sim_stat(self, mode: int = 1) -> bool:
        """SIM_STAT: 1 = one SIMSTAT, 2 = one per cycle, 0 = stop (simulators only)."""
        return self.send(command(Cmd.SIM_STAT, mode))

    def send_aux(self, data: bytes, aux: int = 1) -> bool:
        """Write ``data`` to AUX1 (TTY2) or AUX2 (TTY3): the PTZ camera's control line."""
        return self.send(command(Cmd.TTY2 if aux == 1 else Cmd.TTY3, bytes(data)))

    def request_aux(self, count: int, aux: int = 1) -> bool:
        """Ask for up to ``count`` (1-200) buffered AUX bytes as SERAUX; 0 flushes the buffer."""
        return self.send(command(Cmd.GETAUX if aux == 1 else Cmd.GETAUX2, max(0, min(200, count))))

    def on_aux(self, handler: Callable[[bytes], None], aux: int = 1) -> Callable[[], None]:
        """Deliver the bytes of every SERAUX packet from AUX ``aux`` (camera replies)."""
        kind = PacketType.SERAUX if aux == 1 else PacketType.SERAUX2
        return self.subscribe((kind,), lambda payload, _stamp: handler(decode_seraux(payload).data))

    def _write(self, port: serial.SerialBase, data: bytes) -> None:
        with self._write_lock:
            port.write(data)
            self._last_tx = self._clock()

    # -- connecting ---------------------------------------------------------------------------

    def _open_port(self) -> serial.SerialBase:
        url = self.config.url
        extra: dict[str, Any] = {} if "://" in url else {"exclusive": True}
        try:
            port = serial.serial_for_url(
                url,
                baudrate=self.config.baud,
                timeout=self.config.poll_s,
                write_timeout=1.0,
                **extra,
            )
        except serial.SerialException as e:
            raise _explain_open_error(url, e) from e
        except ValueError as e:
            raise DriverError(f"bad port URL or setting {url!r}: {e}") from e
        return port

    @staticmethod
    def _close_port(port: serial.SerialBase) -> None:
        try:
            port.close()
        except (serial.SerialException, OSError) as e:
            log.debug("closing the port failed: %s", e)

    def _read_packets(self, port: serial.SerialBase) -> list[bytes]:
        """Read what is available (waiting at most ``poll_s``) and return complete payloads."""
        data = port.read(1)
        if data:
            waiting = port.in_waiting
            if waiting:
                data += port.read(waiting)
        payloads = self._reader.feed(data) if data else []
        if payloads:
            self._last_rx = self._clock()
        return payloads

    def _handshake(self, port: serial.SerialBase) -> RobotIdentity:
        """SYNC0/1/2 with restarts; CLOSE a session left open by an earlier client."""
        cfg = self.config
        for attempt in range(1, cfg.sync_attempts + 1):
            port.reset_input_buffer()
            self._reader.reset()
            expect = 0
            self._write(port, command(Cmd.SYNC0))
            deadline = self._clock() + cfg.sync_timeout_s
            while self._clock() < deadline:
                if self._stop.is_set():
                    raise _Stopped
                for payload in self._read_packets(port):
                    kind = payload[0]
                    if kind == expect == PacketType.SYNC2:
                        return decode_sync2(payload)
                    if kind == expect:
                        expect += 1
                        self._write(port, command(expect))
                        deadline = self._clock() + cfg.sync_timeout_s
                    elif is_sip_type(kind) and expect == 0:
                        log.info("%s is still open from an earlier session; closing it", cfg.url)
                        self._write(port, command(Cmd.CLOSE))
                        self._stop.wait(0.3)
                        deadline = 0.0
                        break
            log.debug(
                "SYNC attempt %d/%d to %s: no complete answer", attempt, cfg.sync_attempts, cfg.url
            )
        raise ProtocolError(
            f"no P2OS handshake from {cfg.url} after {cfg.sync_attempts} attempts: is the robot "
            f"switched on, the baud rate ({cfg.baud}) right and no other client connected?"
        )

    def _establish(self, port: serial.SerialBase) -> RobotIdentity:
        """Run one session start on an open port; on success the session is live."""
        try:
            return self._start_session(port)
        except (serial.SerialException, OSError) as e:
            self._session = False
            raise DriverError(f"link to {self.config.url} failed while connecting: {e}") from e

    def _start_session(self, port: serial.SerialBase) -> RobotIdentity:
        cfg = self.config
        self._port = port
        self._link_error = None
        identity = self._handshake(port)
        self._reader.reset()
        setup = [command(Cmd.OPEN), command(Cmd.PULSE), command(Cmd.SONAR, int(cfg.enable_sonar))]
        for number, value in (
            (Cmd.SETA, cfg.trans_accel_mmps2),
            (Cmd.SETA, None if cfg.trans_decel_mmps2 is None else -abs(cfg.trans_decel_mmps2)),
            (Cmd.SETRA, cfg.rot_accel_degps2),
            (Cmd.SETRA, None if cfg.rot_decel_degps2 is None else -abs(cfg.rot_decel_degps2)),
        ):
            if value is not None:
                setup.append(command(number, value))
        setup += [command(Cmd.CONFIG, 1), command(Cmd.ENABLE, 1)]
        if cfg.sim_truth:
            setup.append(command(Cmd.SIM_STAT, 2))
        self._write(port, b"".join(setup))
        with self._lock:
            self.identity = identity
            self._session = True
            for hook in list(self._session_hooks):
                hook()
        got_sip = False
        deadline = self._clock() + cfg.link_timeout_s
        while not got_sip and self._clock() < deadline:
            if self._stop.is_set():
                raise _Stopped
            for payload in self._read_packets(port):
                got_sip = got_sip or is_sip_type(payload[0])
                self._dispatch(payload)
        if not got_sip:
            self._session = False
            raise ProtocolError(
                f"{cfg.url} answered the handshake as {identity.name!r} but sent no SIP within "
                f"{cfg.link_timeout_s} s of OPEN"
            )
        self._fault = None
        log.info(
            "connected to %s: %r, class %r, subclass %r",
            cfg.url,
            identity.name,
            identity.robot_class,
            identity.subclass,
        )
        return identity

    # -- reader thread ------------------------------------------------------------------------

    def _run(self) -> None:
        port = self._port
        while port is not None and not self._stop.is_set():
            try:
                self._serve(port)
                break
            except (_LinkLost, serial.SerialException, OSError) as e:
                reason = str(e) or type(e).__name__
            except Exception as e:  # a bug must not leave the robot driving
                log.exception("P2OS reader failed")
                reason = f"internal error {e!r}"
            self._lose_link(port, reason)
            port = self._reconnect()

    def _serve(self, port: serial.SerialBase) -> None:
        cfg = self.config
        self._last_rx = self._clock()
        while not self._stop.is_set():
            for payload in self._read_packets(port):
                self._dispatch(payload)
            now = self._clock()
            if self._link_error is not None:
                raise _LinkLost(self._link_error)
            if now - self._last_rx > cfg.link_timeout_s:
                raise _LinkLost(f"no packet from the robot for {now - self._last_rx:.1f} s")
            with self._lock:
                hooks = list(self._tick_hooks)
            for hook in hooks:
                hook(now)
            if now - self._last_tx >= cfg.keepalive_s:
                self.send(command(Cmd.PULSE))

    def _lose_link(self, port: serial.SerialBase, reason: str) -> None:
        """Tell the robot to stop (it may still hear us), then drop the port."""
        self._session = False
        try:
            self._write(port, _ZERO_VELOCITY)
        except (serial.SerialException, OSError):
            log.debug("could not send stop on the lost link")
        with self._lock:
            self._fault = f"link to {self.config.url} lost ({reason}); reconnecting"
        log.warning("%s", self._fault)
        self._close_port(port)

    def _reconnect(self) -> serial.SerialBase | None:
        cfg = self.config
        delay = cfg.reconnect_min_s
        attempt = 0
        while not self._stop.wait(delay):
            attempt += 1
            port: serial.SerialBase | None = None
            try:
                port = self._open_port()
                self._establish(port)
            except _Stopped:
                if port is not None:
                    self._close_port(port)
                break
            except (DriverError, serial.SerialException, OSError) as e:
                if port is not None:
                    self._close_port(port)
                self._fault = f"link to {cfg.url} lost; reconnect attempt {attempt} failed: {e}"
                (log.warning if attempt == 1 else log.debug)("%s", self._fault)
                delay = min(2.0 * delay, cfg.reconnect_max_s)
                continue
            if self._stop.is_set():  # close() gave up waiting for us: do its job
                self._shutdown(port)
                break
            self.reconnects += 1
            return port
        self._port = None
        return None

    def _dispatch(self, payload: bytes) -> None:
        now = self._clock()
        kind = payload[0]
        try:
            if kind == PacketType.CONFIG:
                self.robot_config = decode_config(payload)
            elif kind == PacketType.SIM_STAT:
                self.latest_sim_stat = decode_simstat(payload)
        except P2osDecodeError as e:
            self.undecodable += 1
            log.debug("undecodable packet 0x%02x: %s", kind, e)
        with self._lock:
            handlers = list(self._handlers.get(_route(kind), ()))
        for handler in handlers:
            try:
                handler(payload, now)
            except P2osDecodeError as e:
                self.undecodable += 1
                log.debug("undecodable packet 0x%02x: %s", kind, e)
            except Exception:
                log.exception("handler for P2OS packet 0x%02x failed", kind)


def _route(packet_type: int) -> int:
    return 0x30 if is_sip_type(packet_type) else packet_type


def _clamp(value: float, limit: float) -> float:
    if not math.isfinite(value):
        return 0.0
    return max(-limit, min(limit, value))


class P2osBase:
    """The :class:`~agent.ports.BaseDriver` of a P2OS robot (or MobileSim).

    ``command_velocity`` clamps to the configured limits and sends VEL + RVEL (or VEL2) at
    once, coalescing bursts; unchanged commands are refreshed by the reader thread while the
    robot moves. Each SIP becomes one :class:`Odometry` (pose continuous across reconnects,
    stall = either wheel, battery in V, ``truth`` from SIMSTAT when ``sim_truth`` is set).
    """

    def __init__(
        self,
        source: P2osConnection | P2osConfig | str,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Wrap an existing connection (shared with other views) or own a new one.

        Args:
            source: a connection, or a config / URL for a connection this base owns and closes.
            clock: time source for a connection created here (stamps, keep-alive, deadman).
        """
        if isinstance(source, P2osConnection):
            self._conn, self._owns = source, False
        else:
            cfg = P2osConfig(source) if isinstance(source, str) else source
            self._conn, self._owns = P2osConnection(cfg, clock=clock), True
        cfg = self._conn.config
        self._cfg = cfg
        self._lock = threading.Lock()
        self._queue: deque[Odometry] = deque(maxlen=cfg.queue_size)
        self._odometry = SipOdometry(cfg.params)
        self._held: Odometry | None = None
        self._last_sip: Sip | None = None
        self._target = (0.0, 0.0)
        self._pending = False
        self._last_cmd_s = 0.0
        self._last_vel_tx_s = -math.inf
        self._closed = False
        self._removers = [
            self._conn.subscribe(SIP_TYPES, self._on_sip),
            self._conn.subscribe((PacketType.SIM_STAT,), self._on_simstat),
            self._conn.on_session(self._on_session),
            self._conn.on_tick(self._on_tick),
        ]

    @classmethod
    def open(
        cls, source: P2osConfig | str, *, clock: Callable[[], float] = time.monotonic, **overrides: Any
    ) -> P2osBase:
        """Make and connect a base that owns its connection: ``P2osBase.open("socket://...")``;
        ``clock`` as for the constructor."""
        cfg = (
            P2osConfig(source, **overrides)
            if isinstance(source, str)
            else replace(source, **overrides)
        )
        base = cls(cfg, clock=clock)
        try:
            base.connect()
        except BaseException:
            base.close()
            raise
        return base

    @property
    def connection(self) -> P2osConnection:
        """The underlying connection, to attach more views (e.g. :class:`MobileSimLaser`)."""
        return self._conn

    @property
    def identity(self) -> RobotIdentity | None:
        return self._conn.identity

    @property
    def fault(self) -> str | None:
        return "closed" if self._closed else self._conn.fault

    @property
    def last_sip(self) -> Sip | None:
        """The most recent SIP (flags, bumpers, sonar...) for diagnostics."""
        return self._last_sip

    def connect(self) -> RobotIdentity:
        """Connect the underlying connection (idempotent); see :meth:`P2osConnection.connect`."""
        return self._conn.connect()

    def command_velocity(self, v_mps: float, w_radps: float) -> None:
        """Ask for v (m/s) and w (rad/s, CCW+), clamped to the configured limits."""
        target = (_clamp(v_mps, self._cfg.max_v_mps), _clamp(w_radps, self._cfg.max_w_radps))
        now = self._conn.now()
        with self._lock:
            if self._closed:
                return
            self._last_cmd_s = now
            if target != self._target:
                self._target = target
                self._pending = True
            self._flush(now, force=False)

    def stop(self) -> None:
        """Command zero velocity now (no coalescing)."""
        with self._lock:
            self._target = (0.0, 0.0)
            self._pending = True
            self._flush(self._conn.now(), force=True)

    def estop(self) -> None:
        """Emergency stop (E_STOP: maximum deceleration) and a zero target."""
        with self._lock:
            self._target = (0.0, 0.0)
            self._pending = False
            self._last_vel_tx_s = self._conn.now()
        self._conn.send(command(Cmd.E_STOP))

    def truth(self) -> Pose2 | None:
        """The simulator's latest ground-truth pose (needs SIMSTAT: ``sim_truth`` or a request)."""
        stat = self._conn.latest_sim_stat
        return None if stat is None else stat.truth

    def poll(self) -> list[Odometry]:
        """Odometry readings since the last poll, oldest first; never blocks."""
        out: list[Odometry] = []
        q = self._queue
        while q:
            out.append(q.popleft())
        return out

    def close(self) -> None:
        """Zero velocity, disable the motors and (if owned) close the connection. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._conn.send(_ZERO_VELOCITY + command(Cmd.ENABLE, 0))
        for remove in self._removers:
            remove()
        if self._owns:
            self._conn.close()

    def __enter__(self) -> P2osBase:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reader-thread side -------------------------------------------------------------------

    def _velocity_packet(self) -> bytes:
        v, w = self._target
        if self._cfg.use_vel2:
            return vel2(*wheel_units(v, w, self._cfg.params))
        return command(Cmd.VEL, round(v * 1000.0)) + command(Cmd.RVEL, round(math.degrees(w)))

    def _flush(self, now: float, *, force: bool) -> None:
        """Send the pending target unless one went out less than the coalescing interval ago."""
        if not self._pending:
            return
        if not force and now - self._last_vel_tx_s < self._cfg.min_command_interval_s:
            return
        if self._conn.send(self._velocity_packet()):
            self._pending = False
            self._last_vel_tx_s = now

    def _on_tick(self, now: float) -> None:
        cfg = self._cfg
        with self._lock:
            if self._closed:
                return
            moving_cmd = self._target != (0.0, 0.0)
            timeout = cfg.command_timeout_s
            if moving_cmd and timeout is not None and now - self._last_cmd_s > timeout:
                log.warning(
                    "no velocity command for %.1f s: stopping the robot", now - self._last_cmd_s
                )
                self._target = (0.0, 0.0)
                self._pending = True
            if self._pending:
                self._flush(now, force=False)
                return
            sip = self._last_sip
            robot_moving = sip is not None and (sip.left_raw != 0 or sip.right_raw != 0)
            if (moving_cmd or robot_moving) and now - self._last_vel_tx_s >= cfg.keepalive_s:
                self._pending = True
                self._flush(now, force=True)

    def _on_session(self) -> None:
        with self._lock:
            self._odometry.rebase()
            self._target = (0.0, 0.0)
            self._pending = False
            self._held = None

    def _on_sip(self, payload: bytes, stamp_s: float) -> None:
        sip = decode_sip(payload, self._cfg.params)
        with self._lock:
            x, y, theta = self._odometry.update(sip)
            self._last_sip = sip
            odo = Odometry(
                stamp_s=stamp_s,
                pose=Pose2(x, y, theta),
                v_mps=sip.v_mps,
                w_radps=sip.w_radps,
                stalled=sip.stall_left or sip.stall_right,
                battery_v=sip.battery_v,
            )
            if not self._cfg.sim_truth:
                self._queue.append(odo)
                return
            # SIMSTAT follows the SIP of the same cycle: hold the reading until it comes.
            if self._held is not None:
                self._queue.append(self._held)
            self._held = odo

    def _on_simstat(self, payload: bytes, stamp_s: float) -> None:
        truth = decode_simstat(payload).truth
        with self._lock:
            if self._held is not None:
                self._queue.append(replace(self._held, truth=truth))
                self._held = None


P2DX_LASER_MOUNT = Pose2(0.017, 0.008, 0.0)
"""Where MobileSim's p2dx model carries its SICK laser (x, y in m on the robot)."""


class MobileSimLaser:
    """The :class:`~agent.ports.LaserDriver` of MobileSim's simulated SICK laser.

    Shares a :class:`P2osConnection` with the base. Each session sets the field of view and
    resolution (SIM_LRF_SET_FOV_START/END, SIM_LRF_SET_RES) and enables the stream
    (SIM_LRF_ENABLE 1 for 0x60 packets, 2 for 0x61). Readings are assembled into one
    :class:`LaserScan` per scan; beams at or beyond ``max_range_m`` are flagged NO_RETURN.
    """

    def __init__(
        self,
        connection: P2osConnection,
        *,
        extended: bool = False,
        fov_deg: float = 180.0,
        resolution_deg: float = 1.0,
        max_range_m: float = 32.767,
        mount: Pose2 = P2DX_LASER_MOUNT,
        queue_size: int = 16,
    ) -> None:
        if not 0.0 < resolution_deg <= fov_deg <= 360.0:
            raise ValueError("need 0 < resolution_deg <= fov_deg <= 360")
        self._conn = connection
        self._extended = extended
        self._fov_deg = fov_deg
        self._res_deg = resolution_deg
        self._max_range_m = max_range_m
        self._mount = mount
        self._queue: deque[LaserScan] = deque(maxlen=queue_size)
        self._lock = threading.Lock()
        self._parts: list[int] | None = None
        self._next = 0
        self._closed = False
        self.incomplete_scans = 0
        self._removers = [
            connection.subscribe((PacketType.SIM_LASER, PacketType.SIM_LASER_EXT), self._on_chunk),
            connection.on_session(self._on_session),
        ]

    @property
    def fault(self) -> str | None:
        return "closed" if self._closed else self._conn.fault

    def poll(self) -> list[LaserScan]:
        """Complete scans since the last poll, oldest first; never blocks."""
        out: list[LaserScan] = []
        while self._queue:
            out.append(self._queue.popleft())
        return out

    def close(self) -> None:
        """Stop the laser stream; the connection stays open for the other views. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._conn.send(command(Cmd.SIM_LRF_ENABLE, 0))
        for remove in self._removers:
            remove()

    def _on_session(self) -> None:
        with self._lock:
            self._parts = None
        half = self._fov_deg / 2.0
        self._conn.send(
            command(Cmd.SIM_LRF_SET_FOV_START, round(-half))
            + command(Cmd.SIM_LRF_SET_FOV_END, round(half))
            + command(Cmd.SIM_LRF_SET_RES, round(self._res_deg * 100.0))
            + command(Cmd.SIM_LRF_ENABLE, 2 if self._extended else 1)
        )

    def _on_chunk(self, payload: bytes, stamp_s: float) -> None:
        chunk = decode_sim_laser(payload)
        with self._lock:
            if chunk.first == 0:
                if self._parts is not None:
                    self.incomplete_scans += 1
                self._parts = []
            elif self._parts is None or chunk.first != len(self._parts):
                if self._parts is not None:
                    self.incomplete_scans += 1
                self._parts = None
                return
            self._parts.extend(chunk.ranges_mm)
            if len(self._parts) < chunk.total:
                return
            ranges_mm, self._parts = self._parts[: chunk.total], None
        self._queue.append(self._scan(ranges_mm, stamp_s))

    def _scan(self, ranges_mm: list[int], stamp_s: float) -> LaserScan:
        ranges = np.asarray(ranges_mm, dtype=np.float64) / 1000.0
        no_return = ranges >= self._max_range_m
        ranges[no_return] = self._max_range_m
        flags = np.where(no_return, BeamFlag.NO_RETURN, BeamFlag.OK).astype(np.uint8)
        flags.flags.writeable = False
        return LaserScan(
            stamp_s=stamp_s,
            angle_min_rad=math.radians(-self._fov_deg / 2.0),
            angle_increment_rad=math.radians(self._res_deg),
            ranges_m=readonly(ranges),
            max_range_m=self._max_range_m,
            flags=flags,
            mount=self._mount,
        )


class _Closeable(Protocol):
    def close(self) -> None: ...


def close_on_signals(
    *closeables: _Closeable,
    signums: Iterable[int] = (signal.SIGTERM, signal.SIGHUP),
) -> Callable[[], None]:
    """Close drivers (robot stopped, motors off, CLOSE sent) when a signal arrives.

    After closing, the previous handler gets the signal, so the process still terminates the
    way it would have. Ctrl-C needs no handler: KeyboardInterrupt unwinds through the drivers'
    context managers. Main thread only. Returns a function restoring the previous handlers.
    """
    previous: dict[int, Any] = {}

    def restore() -> None:
        for signum, old in previous.items():
            signal.signal(signum, old if old is not None else signal.SIG_DFL)

    def handler(signum: int, _frame: FrameType | None) -> None:
        log.warning("signal %d: stopping the robot", signum)
        for c in closeables:
            try:
                c.close()
            except Exception:
                log.exception("closing %r on signal %d failed", c, signum)
        restore()
        signal.raise_signal(signum)

    for s in signums:
        previous[s] = signal.signal(s, handler)
    return restore
