"""P2OS, the Pioneer 2DX microcontroller protocol: framing, commands and packet decoding.

Pure functions over ``bytes`` (no I/O): the packet frame and its checksum, host command
arguments, stream reassembly (:class:`PacketReader`), the SYNC2 reply, the CONFIG and SERAUX
packets, the firmware's unit conversions and the field cursor the P2OS-family decoders share.
The standard SIP lives in :mod:`agent.wire.p2os_sip`, MobileSim's extensions in
:mod:`agent.wire.mobilesim`; the robot side (what an emulator encodes) in
``sim_agent.emulators.p2os_robot_side``.

Wire facts follow the ActivMedia P2OS manual, ARIA and MobileSim as written up in the project's
protocol notes (``p2os.md``, ``mobilesim.md``). Where the references disagree these rules are
ours: VEL2 is sent in Player's form (always 0x3B, raw bytes, each wheel clamped to +-127) and
ARIA's sign-and-magnitude form is accepted when decoding.

Units: the wire carries mm, mm/s, degrees and firmware "conversion factor" units.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum
from types import MappingProxyType

from agent.wire.errors import WireError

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
"""Largest positive int argument (ARIA's ``comInt`` takes a signed 16-bit value)."""
NEG_INT_ARG_LIMIT = 32768
"""Largest negative magnitude: ``1B 00 80`` carries -32768 (sign in the type byte, magnitude
in the word), as ARIA sends it."""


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


class P2osDecodeError(WireError):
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

    The value is clamped to -32768..32767, a signed 16-bit value as ARIA's ``comInt`` takes it:
    -32768 goes out as ``1B 00 80`` (magnitude 32768), not clamped to -32767.
    """
    v = max(-NEG_INT_ARG_LIMIT, min(INT_ARG_LIMIT, int(value)))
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
            to -32768..32767); bytes or str for a 0x2B length-prefixed block (TTY2/TTY3 carry the PTZ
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


# --------------------------------------------------------------------------------------------
# Stream reassembly
# --------------------------------------------------------------------------------------------


class PacketReader:
    """Reassembles packets from an arbitrary byte stream (either direction).

    Hunts for ``FA FB`` byte by byte, rejects byte counts outside 3..200 and bad checksums
    (counting each) and resumes hunting one byte after the rejected header, so a valid packet
    that starts inside a corrupt one is still found. ``accept``, when given, checks a payload
    whose checksum matched against its type's layout (e.g. a SIP's length against its sonar
    count): a dropped byte makes a frame run one byte into the next packet, and the 16-bit
    checksum lets 1 in 65536 such frames through, which would swallow the real packet after
    it; a frame ``accept`` refuses is counted in ``bad_layout`` and hunted past like a bad
    checksum. Such a frame ends on the next packet's ``FA``, so after an accepted frame whose
    last byte is ``FA`` the hunt resumes at that byte: whatever its layout, a frame that ran
    into the next packet never swallows it. Never raises; holds at most one partial packet
    (and a shared ``FA``) between calls.
    """

    def __init__(self, accept: Callable[[bytes], bool] | None = None) -> None:
        self._buf = bytearray()
        self._accept = accept
        self.packets = 0
        self.bad_layout = 0
        self.bad_length = 0
        self.bad_checksum = 0
        self.dropped_bytes = 0

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a packet (never more than one packet; after a
        packet whose last byte is FA, that byte, which may start the next header)."""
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
            if self._accept is not None and not self._accept(payload):
                self.bad_layout += 1
                self.dropped_bytes += 1
                i += 1
                continue
            out.append(payload)
            self.packets += 1
            i = end
            if buf[end - 1] == HEADER[0]:
                # the frame's last byte may be the next header's first (a frame that ran into
                # the next packet): hunt from it, so that packet is not swallowed
                i = end - 1
                self.dropped_bytes -= 1  # the hunt counts it again when it skips it
        del buf[:i]
        return out


# --------------------------------------------------------------------------------------------
# Little-endian fields (shared by the P2OS-family decoders and the robot-side encoders)
# --------------------------------------------------------------------------------------------

_FMT = {"u8": "<B", "s8": "<b", "u16": "<H", "s16": "<h", "u32": "<I", "s32": "<i"}


class FieldCursor:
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


def pack_field(kind: str, value: int | str) -> bytes:
    """One field as the firmware lays it out: the inverse of :meth:`FieldCursor.read`."""
    if kind == "str":
        return str(value).encode("latin-1") + b"\0"
    assert isinstance(value, int)
    return struct.pack(_FMT[kind], value)


def field_size(kind: str) -> int:
    """Bytes of a fixed-size field kind (``u8`` ... ``s32``)."""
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


def decode_sync2(payload: bytes) -> RobotIdentity:
    """Decode a SYNC2 reply; missing strings come back empty (some peers send fewer)."""
    if not payload or payload[0] != PacketType.SYNC2:
        raise P2osDecodeError("not a SYNC2 reply")
    c = FieldCursor(payload, 1)
    parts = [c.cstr() if c.remaining > 0 else "" for _ in range(3)]
    return RobotIdentity(*parts)


# --------------------------------------------------------------------------------------------
# CONFIG packet
# --------------------------------------------------------------------------------------------

CONFIG_FIELDS: tuple[tuple[str, str, int | str], ...] = (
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
"""(name, field kind, MobileSim's p2dx default) of every CONFIG field, in firmware order."""
CONFIG_FIELD_NAMES = tuple(name for name, _, _ in CONFIG_FIELDS)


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


def decode_config(payload: bytes) -> RobotConfig:
    """Decode a CONFIG packet field by field, stopping where an older firmware's packet ends."""
    if not payload or payload[0] != PacketType.CONFIG:
        raise P2osDecodeError("not a CONFIG packet")
    c = FieldCursor(payload, 1)
    values: dict[str, int | str] = {}
    for name, kind, _ in CONFIG_FIELDS:
        if c.remaining <= 0 or (kind != "str" and c.remaining < field_size(kind)):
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


def decode_seraux(payload: bytes) -> SerAux:
    if not payload or payload[0] not in (PacketType.SERAUX, PacketType.SERAUX2):
        raise P2osDecodeError("not a SERAUX packet")
    return SerAux(1 if payload[0] == PacketType.SERAUX else 2, bytes(payload[1:]))


# --------------------------------------------------------------------------------------------
# Units
# --------------------------------------------------------------------------------------------


def wheel_units(v_mps: float, w_radps: float, params: RobotParams = P2DX) -> tuple[int, int]:
    """(left, right) VEL2 units for a forward speed and turn rate (not yet clamped)."""
    half_diff_mmps = w_radps / params.diff_conv_rad_per_mm
    v_mmps = v_mps * 1000.0
    return (
        round((v_mmps - half_diff_mmps) / params.vel2_div_mmps),
        round((v_mmps + half_diff_mmps) / params.vel2_div_mmps),
    )
