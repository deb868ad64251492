"""SICK LMS 200/291 laser scanner: telegram codec and serial driver (RS-232 / RS-422).

The codec half is pure (no I/O) and serves both sides of the line: the driver decodes
sensor replies and the emulator (``sim_agent.emulators.sick_lms``) encodes them. Telegram layout,
CRC and command codes follow the SICK LMS 2xx telegram listing as implemented by sicktoolbox,
ARIA and Player (see ``shared/protocols/sick_lms2xx.md``):

    STX(0x02) ADDR LEN(LE16) CMD DATA... [STATUS] CRC(LE16)

LEN counts CMD + DATA (+ STATUS in sensor replies); the CRC covers STX up to the last
data/status byte. Sensor replies carry address ``0x80 + LMS address`` and end in a status byte.

The driver half (:class:`SickLmsDriver`) owns the port in a reader thread: it finds the
sensor's baud rate, configures variant and units, raises the baud rate, streams 0xB0
telegrams into a bounded queue of :class:`~agent.types.LaserScan` and recovers by itself
from a lost link, a power cycle or a sensor that stops talking.
"""

from __future__ import annotations

import errno
import logging
import math
import select
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass, field
from enum import IntEnum
from types import MappingProxyType
from typing import Final

import numpy as np
import serial
from numpy.typing import ArrayLike, NDArray

from agent.ports import (
    DeviceNotFound,
    DriverError,
    PermissionDeniedOnPort,
    ProtocolError,
)
from agent.types import BeamFlag, LaserScan, Pose2

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# Protocol constants
# --------------------------------------------------------------------------------------------

STX: Final = 0x02
ACK: Final = 0x06
NAK: Final = 0x15
REPLY_ADDRESS_BIT: Final = 0x80
MAX_LEN: Final = 812
"""Largest LEN field accepted (sicktoolbox's cap; a 401-value scan has LEN 806)."""
STATUS_OK: Final = 0x10
"""Status byte an LMS sends in normal operation."""
PASSWORD: Final = b"SICK_LMS"
"""Factory password for installation mode."""
CONFIG_BLOCK_LEN: Final = 34
"""Bytes of the configuration block after command 0x77 (and after reply code 0xF4)."""
STATUS_DATA_LEN: Final = 152
"""Data bytes of an 0xB1 status reply (without the reply code and the status byte)."""
MIRROR_HZ: Final = 75.0
"""Mirror revolutions per second; one revolution scans the field at 1° steps."""


class Command(IntEnum):
    """Host → LMS command codes."""

    RESET = 0x10
    MODE = 0x20
    REQUEST_VALUES = 0x30
    STATUS = 0x31
    ERRORS = 0x32
    TYPE = 0x3A
    VARIANT = 0x3B
    READ_CONFIG = 0x74
    WRITE_CONFIG = 0x77


class Reply(IntEnum):
    """LMS → host reply codes (request code + 0x80, except the power-up and 0x92)."""

    POWER_UP = 0x90
    RESET = 0x91
    NOT_ACKNOWLEDGED = 0x92
    MODE = 0xA0
    VALUES = 0xB0
    STATUS = 0xB1
    ERRORS = 0xB2
    TYPE = 0xBA
    VARIANT = 0xBB
    CONFIG = 0xF4
    CONFIG_WRITTEN = 0xF7


class Mode(IntEnum):
    """Operating-mode bytes of command 0x20 (first data byte)."""

    INSTALLATION = 0x00
    DIAGNOSTIC = 0x10
    CONTINUOUS = 0x24
    REQUEST = 0x25
    BAUD_38400 = 0x40
    BAUD_19200 = 0x41
    BAUD_9600 = 0x42
    BAUD_500000 = 0x48


BAUD_MODES: Final = MappingProxyType(
    {
        9600: Mode.BAUD_9600,
        19200: Mode.BAUD_19200,
        38400: Mode.BAUD_38400,
        500000: Mode.BAUD_500000,
    }
)
"""Baud rate → mode byte that switches the LMS to it."""
BAUD_OF_MODE: Final = MappingProxyType({int(m): b for b, m in BAUD_MODES.items()})
"""Mode byte → baud rate (inverse of :data:`BAUD_MODES`)."""
POWER_ON_BAUD: Final = 9600
"""Rate an LMS talks at after power-up (a baud telegram's setting is not kept)."""


class Units(IntEnum):
    """Measuring units; the value is both the configuration byte and count-word bits 14-15."""

    CM = 0
    MM = 1
    DM = 2  # 10 cm

    @property
    def metres(self) -> float:
        """Length of one range count in metres."""
        return (0.01, 0.001, 0.1)[self.value]


@dataclass(frozen=True, slots=True)
class RangeMode:
    """Bit layout of a 16-bit measured value in one measuring mode (configuration byte 5).

    ``value_bits`` low bits hold the range (in :class:`Units`); the bits above are flags.
    ``dazzle_bit`` is the bit index of the dazzle flag (only measuring mode 0x00 has one).
    """

    code: int
    value_bits: int
    dazzle_bit: int | None = None

    @property
    def mask(self) -> int:
        return (1 << self.value_bits) - 1

    @property
    def first_error_code(self) -> int:
        """Smallest value that is an error/overflow code (0x1FF7 in 13-bit modes), not a range."""
        return self.mask - 8


RANGE_MODES: Final = MappingProxyType(
    {
        0x00: RangeMode(0x00, 13, dazzle_bit=15),
        0x01: RangeMode(0x01, 13),
        0x02: RangeMode(0x02, 13),
        0x03: RangeMode(0x03, 14),
        0x04: RangeMode(0x04, 14),
        0x05: RangeMode(0x05, 15),
        0x06: RangeMode(0x06, 15),
        0x0F: RangeMode(0x0F, 16),
    }
)
"""Measuring modes with range values (0x3F, reflectivity, is not supported)."""


@dataclass(frozen=True, slots=True)
class Variant:
    """Field of view (degrees) and angular resolution (1/100 degree) of a scan."""

    fov_deg: int
    resolution_cdeg: int

    def __post_init__(self) -> None:
        if (self.fov_deg, self.resolution_cdeg) not in _VARIANTS:
            raise ValueError(
                f"unsupported LMS variant {self.fov_deg}°/{self.resolution_cdeg / 100}°: use "
                "180° with 1° or 0.5°, or 100° with 1°, 0.5° or 0.25°"
            )

    @property
    def values(self) -> int:
        """Measured values per complete scan."""
        return self.fov_deg * 100 // self.resolution_cdeg + 1

    @property
    def angle_min_rad(self) -> float:
        """Bearing of the first value (right-hand edge of the field)."""
        return -math.radians(self.fov_deg) / 2.0

    @property
    def increment_rad(self) -> float:
        return math.radians(self.resolution_cdeg / 100.0)

    @property
    def revolutions(self) -> int:
        """Mirror revolutions per complete scan (finer resolutions are interlaced)."""
        return 100 // self.resolution_cdeg

    def encode(self) -> bytes:
        """Data of the 0x3B telegram: angle and resolution, little-endian words."""
        return struct.pack("<HH", self.fov_deg, self.resolution_cdeg)

    @staticmethod
    def from_count(values: int) -> Variant:
        """The variant whose complete scan has ``values`` values; ProtocolError if none."""
        for fov, res in _VARIANTS:
            if fov * 100 // res + 1 == values:
                return Variant(fov, res)
        raise ProtocolError(f"no LMS variant sends {values} values per scan")


_VARIANTS: Final = frozenset({(180, 100), (180, 50), (100, 100), (100, 50), (100, 25)})

# --------------------------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------------------------


def crc16(data: bytes) -> int:
    """SICK's CRC-16 (generator 0x8005, previous byte folded in) over ``data``.

    ``data`` is the telegram from STX up to the last data/status byte; the result is sent
    low byte first. Not a standard table-driven CRC: each step XORs the current byte in the
    low half and the previous byte in the high half of the register.
    """
    crc = 0
    prev = 0
    for b in data:
        crc = ((crc & 0x7FFF) << 1) ^ 0x8005 if crc & 0x8000 else crc << 1
        crc ^= b | (prev << 8)
        prev = b
    return crc


def build_telegram(command: int, data: bytes = b"", address: int = 0) -> bytes:
    """A complete telegram: header, ``command``, ``data`` (with any status byte) and CRC.

    ``address`` is the LMS address for host → LMS telegrams and ``0x80 + address`` for
    replies. Raises ValueError when the telegram would exceed :data:`MAX_LEN`.
    """
    length = 1 + len(data)
    if length > MAX_LEN:
        raise ValueError(f"telegram of LEN {length} exceeds the LMS limit of {MAX_LEN}")
    body = bytes((STX, address & 0xFF, length & 0xFF, length >> 8, command & 0xFF)) + data
    return body + struct.pack("<H", crc16(body))


@dataclass(frozen=True, slots=True)
class Telegram:
    """One received unit: a framed telegram or a single ACK/NAK byte.

    For ACK/NAK, ``address`` is None and ``command`` is 0x06/0x15. In sensor replies
    (address bit 0x80 set) ``status`` is the trailing status byte and ``data`` excludes it;
    host telegrams have ``status`` None.
    """

    address: int | None
    command: int
    data: bytes = b""
    status: int | None = None

    @property
    def is_ack(self) -> bool:
        return self.address is None and self.command == ACK

    @property
    def is_nak(self) -> bool:
        return self.address is None and self.command == NAK

    def encode(self) -> bytes:
        """The bytes of this unit on the wire."""
        if self.address is None:
            return bytes((self.command,))
        tail = b"" if self.status is None else bytes((self.status,))
        return build_telegram(self.command, self.data + tail, self.address)


class TelegramReader:
    """Incremental telegram parser that resynchronises after garbage and never raises.

    Bytes are searched for STX; a candidate is accepted when its address is acceptable,
    its LEN is plausible and its CRC matches, otherwise the parser moves one byte on. A
    candidate that cannot complete yet is abandoned early when a complete valid telegram
    starts inside it, so a false STX in line noise never hides the next real telegram.
    Single ACK/NAK bytes between telegrams are reported as :class:`Telegram` markers (line
    noise can fake one; callers treat them as hints).

    ``addresses`` restricts accepted address bytes (the driver accepts only replies from its
    LMS, the emulator only telegrams to it); None accepts any. Valid telegrams to other
    addresses are skipped whole and counted in ``foreign_telegrams``.

    Bytes can arrive one at a time (a serial port at 38400 baud): each STX inside a pending
    candidate is classified once, and an incomplete one is looked at again only when enough
    bytes for it have arrived, so a telegram fed byte by byte costs no more than linear work.
    """

    def __init__(self, addresses: Collection[int] | None = None) -> None:
        self._addresses = None if addresses is None else frozenset(addresses)
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._seen = 0  # stream offset up to which STX bytes inside candidates were classified
        self._waiting: dict[int, int] = {}  # incomplete inner candidate -> stream length it needs
        self._wake: float = 0  # while a candidate is pending: stream length worth looking at
        self.telegrams = 0
        self.foreign_telegrams = 0
        self.crc_errors = 0
        self.framing_errors = 0
        self.discarded_bytes = 0

    def reset(self) -> None:
        """Drop buffered bytes (after a baud change or reconnect); counters are kept."""
        self._base += len(self._buf)
        self._seen = self._base
        self._buf.clear()
        self._waiting.clear()
        self._wake = 0

    @property
    def buffered(self) -> int:
        """Bytes held back after the last :meth:`feed`: the start of an incomplete telegram.

        They all arrived after the last unit that feed returned ended.
        """
        return len(self._buf)

    def feed(self, data: bytes) -> list[Telegram]:
        """Add received bytes; return the units completed by them, oldest first."""
        buf = self._buf
        buf += data
        if self._wake > self._base + len(buf) and STX not in data:
            # a candidate is pending and these bytes neither complete it, nor any candidate
            # inside it, nor start a new one: nothing can change
            self._seen = self._base + len(buf)
            return []
        self._wake = 0
        out: list[Telegram] = []
        pos = 0
        while pos < len(buf):
            start = buf.find(STX, pos)
            if start < 0:
                start = len(buf)
            if start > pos:
                self._skip(buf, pos, start, out)
                pos = start
                continue
            status, end = self._check(buf, start)
            if status == "ok":
                out.append(self._unit(buf, start, end))
                self.telegrams += 1
                pos = end
            elif status == "foreign":
                self.foreign_telegrams += 1
                pos = end
            elif status == "short" and not self._valid_inside(buf, start):
                # wait for more bytes: nothing changes before this many have arrived
                self._wake = min(self._needs(buf, start), *self._waiting.values(), math.inf)
                break
            else:
                if status == "crc":
                    self.crc_errors += 1
                else:
                    self.framing_errors += 1
                self.discarded_bytes += 1
                pos = start + 1
        del buf[:pos]
        self._base += pos
        self._seen = max(self._seen, self._base)
        if self._waiting:
            self._waiting = {k: n for k, n in self._waiting.items() if k >= self._base}
        return out

    def _skip(self, buf: bytearray, pos: int, stop: int, out: list[Telegram]) -> None:
        for b in buf[pos:stop]:
            if b in (ACK, NAK):
                out.append(Telegram(None, b))
            else:
                self.discarded_bytes += 1

    def _check(self, buf: bytearray, start: int) -> tuple[str, int]:
        """Classify the candidate at ``start``: ok, foreign, short, crc or framing.

        A complete, CRC-valid telegram to another address (e.g. the host's own echo on a
        shared line) is "foreign" and skipped whole; an incomplete one is not waited for.
        """
        have = len(buf) - start
        foreign = have >= 2 and self._addresses is not None and buf[start + 1] not in self._addresses
        if have < 4:
            return ("framing" if foreign else "short"), 0
        length = buf[start + 2] | (buf[start + 3] << 8)
        minimum = 2 if buf[start + 1] & REPLY_ADDRESS_BIT else 1
        if not minimum <= length <= MAX_LEN:
            return "framing", 0
        end = start + length + 6
        if len(buf) < end:
            return ("framing" if foreign else "short"), 0
        crc = buf[end - 2] | (buf[end - 1] << 8)
        if crc16(buf[start : end - 2]) != crc:
            return ("framing" if foreign else "crc"), 0
        return ("foreign" if foreign else "ok"), end

    def _valid_inside(self, buf: bytearray, start: int) -> bool:
        """Whether a complete valid telegram starts after ``start`` (the candidate is false).

        Bytes never change once received, so a verdict on an inner candidate is final
        except "short", which is kept in ``_waiting`` with the stream length it needs.
        """
        base, have = self._base, self._base + len(buf)
        for key, need in list(self._waiting.items()):
            k = key - base
            if k <= start or need > have:
                continue
            status = self._check(buf, k)[0]
            if status == "ok":
                return True
            if status == "short":
                self._waiting[key] = self._needs(buf, k)
            else:
                del self._waiting[key]
        k = buf.find(STX, max(start + 1, self._seen - base))
        while k >= 0:
            status = self._check(buf, k)[0]
            if status in ("ok", "short"):
                self._waiting[base + k] = self._needs(buf, k)
                if status == "ok":
                    self._seen = base + k + 1
                    return True
            k = buf.find(STX, k + 1)
        self._seen = have
        return False

    def _needs(self, buf: bytearray, k: int) -> int:
        """Stream length at which the candidate at ``k`` can be complete (the header first)."""
        if len(buf) - k < 4:
            return self._base + k + 4
        return self._base + k + (buf[k + 2] | (buf[k + 3] << 8)) + 6

    @staticmethod
    def _unit(buf: bytearray, start: int, end: int) -> Telegram:
        address = buf[start + 1]
        payload = bytes(buf[start + 4 : end - 2])
        if address & REPLY_ADDRESS_BIT:
            return Telegram(address, payload[0], payload[1:-1], payload[-1])
        return Telegram(address, payload[0], payload[1:])


def encode_reply(code: int, data: bytes = b"", status: int = STATUS_OK, address: int = 0) -> bytes:
    """A sensor reply telegram: reply ``code``, ``data``, the status byte and CRC."""
    return build_telegram(code, data + bytes((status,)), REPLY_ADDRESS_BIT | address)


def encode_power_up(
    ident: bytes = b"LMS200;30106;V02.10 ", status: int = STATUS_OK, address: int = 0
) -> bytes:
    """The 0x90 telegram an LMS sends unprompted when it has booted (ASCII identification)."""
    return encode_reply(Reply.POWER_UP, ident, status, address)


# --------------------------------------------------------------------------------------------
# Measured values (0xB0)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Scan:
    """One decoded 0xB0 telegram.

    ``values`` are the range fields in ``units`` (flag bits removed), ``flag_bits`` the bits
    above them shifted down, ``ranges_m`` the values in metres. ``no_return`` marks error or
    overflow codes (≥ 0x1FF7 in 13-bit modes), ``dazzle`` the dazzle bit of mode 0x00.
    Bearings are CCW from the sensor's forward axis: value i at angle_min + i·increment.
    For a partial scan, ``partial_offset_cdeg`` is its angular offset (0, 25, 50 or 75).
    """

    values: NDArray[np.uint16]
    flag_bits: NDArray[np.uint8]
    ranges_m: NDArray[np.float64]
    no_return: NDArray[np.bool_]
    dazzle: NDArray[np.bool_]
    units: Units
    range_mode: RangeMode
    angle_min_rad: float
    angle_increment_rad: float
    partial: bool = False
    partial_offset_cdeg: int = 0
    scan_index: int | None = None
    status: int | None = None

    @property
    def bearings_rad(self) -> NDArray[np.float64]:
        return self.angle_min_rad + self.angle_increment_rad * np.arange(len(self.values))

    @property
    def max_range_m(self) -> float:
        """First unrepresentable range: every valid reading is below it."""
        return self.range_mode.first_error_code * self.units.metres


def decode_measurements(
    telegram: Telegram, measuring_mode: int = 0x00, variant: Variant | None = None
) -> Scan:
    """Decode a 0xB0 reply into ranges (m), bearings (rad) and per-value flags.

    ``measuring_mode`` (configuration byte 5) selects the value mask; it is not in the
    telegram. ``variant`` is checked against the value count; without it the variant is
    inferred from the count, and a count no variant has gets a fan of 1° steps centred on
    the forward axis (LMS fields are symmetric). Partial scans are 1° steps shifted by their
    offset. A trailing real-time scan index (availability flag 0x02) is recognised by the
    length. Raises ProtocolError on a malformed telegram.
    """
    if telegram.command != Reply.VALUES:
        raise ProtocolError(f"expected a 0xB0 telegram, got 0x{telegram.command:02X}")
    mode = RANGE_MODES.get(measuring_mode)
    if mode is None:
        raise ProtocolError(f"measuring mode 0x{measuring_mode:02X} has no range values")
    data = telegram.data
    if len(data) < 2:
        raise ProtocolError("0xB0 telegram without a count word")
    count = data[0] | (data[1] << 8)
    n = count & 0x3FF
    unit_code = count >> 14
    if unit_code == 3:
        raise ProtocolError(f"0xB0 count word 0x{count:04X} has undefined units")
    extra = len(data) - 2 - 2 * n
    if extra not in (0, 1):
        raise ProtocolError(f"0xB0 telegram announces {n} values but carries {len(data) - 2} bytes")
    raw = np.frombuffer(data, dtype="<u2", count=n, offset=2).astype(np.uint16)
    partial = bool(count & 0x2000)
    offset_cdeg = 25 * ((count >> 11) & 0x3)
    angle_min, increment = _scan_geometry(n, partial, offset_cdeg, variant)
    units = Units(unit_code)
    values = raw & np.uint16(mode.mask)
    dazzle = (raw >> mode.dazzle_bit) & 1 == 1 if mode.dazzle_bit is not None else np.zeros(n, dtype=np.bool_)
    return Scan(
        values=values,
        flag_bits=(raw >> mode.value_bits).astype(np.uint8),
        ranges_m=values * units.metres,
        no_return=values >= mode.first_error_code,
        dazzle=dazzle,
        units=units,
        range_mode=mode,
        angle_min_rad=angle_min,
        angle_increment_rad=increment,
        partial=partial,
        partial_offset_cdeg=offset_cdeg,
        scan_index=data[-1] if extra else None,
        status=telegram.status,
    )


def _scan_geometry(n: int, partial: bool, offset_cdeg: int, variant: Variant | None) -> tuple[float, float]:
    """First bearing and increment (rad) of a scan of ``n`` values."""
    if variant is not None:
        expected = variant.fov_deg + 1 if partial else variant.values
        if n != expected:
            raise ProtocolError(f"scan has {n} values, variant {variant} sends {expected}")
        if not partial:
            return variant.angle_min_rad, variant.increment_rad
    elif not partial:
        try:
            v = Variant.from_count(n)
        except ProtocolError:
            pass
        else:
            return v.angle_min_rad, v.increment_rad
    one = math.radians(1.0)
    return -one * (n - 1) / 2.0 + math.radians(offset_cdeg / 100.0), one


def encode_ranges(
    ranges_m: ArrayLike,
    units: Units,
    measuring_mode: int = 0x00,
    *,
    no_return: ArrayLike | None = None,
    dazzle: ArrayLike | None = None,
) -> NDArray[np.uint16]:
    """Sensor side: ranges in metres → 16-bit measured values.

    Ranges that are not finite, negative, flagged ``no_return`` or beyond the representable
    range become the all-ones "no echo" code; ``dazzle`` sets the dazzle bit (mode 0x00 only).
    """
    mode = RANGE_MODES[measuring_mode]
    r = np.asarray(ranges_m, dtype=np.float64)
    finite = np.isfinite(r)
    counts = np.rint(np.where(finite, r, 0.0) / units.metres)
    bad = ~finite | (counts < 0) | (counts >= mode.first_error_code)
    if no_return is not None:
        bad |= np.asarray(no_return, dtype=np.bool_)
    values = np.where(bad, mode.mask, counts).astype(np.uint16)
    if dazzle is not None and mode.dazzle_bit is not None:
        values |= np.asarray(dazzle, dtype=np.uint16) << np.uint16(mode.dazzle_bit)
    return values


def encode_measurements(
    values: ArrayLike,
    units: Units,
    *,
    partial_offset_cdeg: int | None = None,
    scan_index: int | None = None,
    status: int = STATUS_OK,
    address: int = 0,
) -> bytes:
    """Sensor side: a 0xB0 telegram carrying raw 16-bit ``values`` (flag bits included).

    ``partial_offset_cdeg`` (0, 25, 50, 75) marks a partial scan; None a complete one.
    ``scan_index`` appends the real-time scan index byte.
    """
    raw = np.asarray(values, dtype="<u2")
    count = len(raw) | (int(units) << 14)
    if partial_offset_cdeg is not None:
        count |= 0x2000 | ((partial_offset_cdeg // 25) & 0x3) << 11
    data = struct.pack("<H", count) + raw.tobytes()
    if scan_index is not None:
        data += bytes((scan_index & 0xFF,))
    return encode_reply(Reply.VALUES, data, status, address)


# --------------------------------------------------------------------------------------------
# Status (0xB1) and configuration block (0x74 / 0x77)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LmsStatus:
    """The fields of an 0xB1 status reply that the driver logs and checks."""

    software_version: str
    operating_mode: int
    device_status: int
    measuring_mode: int
    fov_deg: int
    resolution_cdeg: int
    address: int
    units: int


def encode_status_data(
    *,
    operating_mode: int,
    variant: Variant,
    measuring_mode: int,
    units: Units,
    address: int = 0,
    software_version: bytes = b"V02.10 ",
    motor_revolutions: int = 4500,
) -> bytes:
    """Sensor side: the data of an 0xB1 reply (offsets from sicktoolbox, the rest zero)."""
    d = bytearray(STATUS_DATA_LEN)
    d[0:7] = software_version[:7].ljust(7)
    d[7] = operating_mode
    d[8] = 0  # device status: OK
    d[66:68] = struct.pack("<H", motor_revolutions)
    d[101] = measuring_mode
    d[106:110] = variant.encode()
    d[119] = address
    d[121] = int(units)
    return bytes(d)


def decode_status(telegram: Telegram) -> LmsStatus:
    """Decode an 0xB1 reply; ProtocolError if it is too short."""
    d = telegram.data
    if telegram.command != Reply.STATUS or len(d) < 122:
        raise ProtocolError(f"malformed status reply 0x{telegram.command:02X} of {len(d)} bytes")
    fov, res = struct.unpack_from("<HH", d, 106)
    return LmsStatus(
        software_version=d[0:7].decode("ascii", "replace").strip(),
        operating_mode=d[7],
        device_status=d[8],
        measuring_mode=d[101],
        fov_deg=fov,
        resolution_cdeg=res,
        address=d[119],
        units=d[121],
    )


def default_config_block() -> bytes:
    """Sensor side: a factory-like configuration block (mode 0x00, cm units)."""
    block = bytearray(CONFIG_BLOCK_LEN)
    block[2] = 0x46  # stop threshold
    return bytes(block)


def patch_config_block(block: bytes, measuring_mode: int, units: Units) -> bytes:
    """``block`` with measuring mode (byte 5) and units (byte 6) replaced."""
    if len(block) < 7:
        raise ProtocolError(f"configuration block of {len(block)} bytes is too short")
    out = bytearray(block)
    out[5] = measuring_mode
    out[6] = int(units)
    return bytes(out)


def wire_time_s(n_bytes: int, baud: int) -> float:
    """Seconds ``n_bytes`` take on an 8N1 line (10 bits per byte)."""
    return n_bytes * 10.0 / baud


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SickLmsConfig:
    """How to reach and set up one LMS.

    ``port`` is a pyserial URL (``/dev/ttyUSB0``, ``socket://host:port``, ``loop://``).
    ``baud`` is the operating rate: 38400 on RS-232, 500000 on RS-422. ``mount`` is the
    sensor pose on the robot. Timeouts are seconds: ``reply_timeout_s`` for ordinary replies
    and each baud probe, ``mode_timeout_s`` for mode changes, ``config_timeout_s`` for
    configuration writes, ``scan_timeout_s`` the longest gap between scans before the sensor
    counts as silent, ``settle_s`` the pause after a baud change, ``retry_delay_s`` the pause
    between recovery attempts.
    """

    port: str
    baud: int = 38400
    fov_deg: int = 180
    resolution_deg: float = 0.5
    units: Units = Units.MM
    measuring_mode: int = 0x00
    mount: Pose2 = field(default_factory=lambda: Pose2(0.0, 0.0, 0.0))
    address: int = 0
    password: bytes = PASSWORD
    reply_timeout_s: float = 1.0
    mode_timeout_s: float = 3.0
    config_timeout_s: float = 15.0
    scan_timeout_s: float = 2.0
    settle_s: float = 0.25
    retry_delay_s: float = 1.0
    tries: int = 3
    probe_tries: int = 2
    queue_size: int = 32

    def __post_init__(self) -> None:
        if self.baud not in BAUD_MODES:
            raise ValueError(f"baud {self.baud} is not one of {sorted(BAUD_MODES)}")
        Variant(self.fov_deg, round(self.resolution_deg * 100))  # raises if unsupported
        if self.measuring_mode not in RANGE_MODES:
            raise ValueError(f"measuring mode 0x{self.measuring_mode:02X} has no range values")
        if not 0 <= self.address < REPLY_ADDRESS_BIT:
            raise ValueError(f"LMS address {self.address} must be 0..127")
        if len(self.password) != 8:
            raise ValueError("the installation-mode password has 8 characters")
        if min(self.tries, self.probe_tries, self.queue_size) < 1:
            raise ValueError("tries, probe_tries and queue_size must be at least 1")

    @property
    def variant(self) -> Variant:
        return Variant(self.fov_deg, round(self.resolution_deg * 100))


@dataclass(frozen=True, slots=True)
class DriverStats:
    """Counters since the driver started."""

    scans: int
    dropped_scans: int
    decode_errors: int
    crc_errors: int
    framing_errors: int
    initialisations: int


class _NoAnswer(DriverError):
    """The sensor did not answer in time."""


class _SensorRestarted(DriverError):
    """The sensor sent its power-up telegram: it lost its baud rate and mode."""


class _Stopped(Exception):
    """close() was called; unwind the reader thread."""


def open_port(url: str, baud: int = POWER_ON_BAUD) -> serial.SerialBase:
    """Open a pyserial URL non-blocking, turning failures into typed driver errors."""
    try:
        return serial.serial_for_url(url, baudrate=baud, timeout=0, exclusive=True)
    except ValueError as e:
        raise DriverError(f"invalid port {url!r}: {e}") from e
    except serial.SerialException as e:
        raise _port_error(url, e) from e


def _port_error(url: str, exc: BaseException) -> DriverError:
    """Map an open failure to DeviceNotFound / PermissionDeniedOnPort / DriverError."""
    code = None
    e: BaseException | None = exc
    while e is not None and code is None:
        code = getattr(e, "errno", None)
        e = e.__cause__ or e.__context__
    if code in (errno.EACCES, errno.EPERM):
        return PermissionDeniedOnPort(
            f"permission denied on {url}: add your user to the dialout group "
            "(sudo usermod -aG dialout $USER) and log in again"
        )
    if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO, errno.ECONNREFUSED, errno.EHOSTUNREACH):
        return DeviceNotFound(f"no LMS port at {url}: {exc}")
    if code == errno.EBUSY:
        return DriverError(f"{url} is in use by another program: {exc}")
    return DriverError(f"cannot open {url}: {exc}")


class _Link:
    """The open port: non-blocking reads with a bounded wait, and the host baud rate."""

    def __init__(self, port: serial.SerialBase) -> None:
        self.port = port
        try:
            self._fd: int | None = port.fileno()
        except (AttributeError, NotImplementedError, serial.SerialException):
            self._fd = None  # e.g. loop://: poll instead of select

    def read(self, wait_s: float) -> bytes:
        """Bytes available now, waiting up to ``wait_s`` for the first one."""
        if self._fd is not None:
            ready, _, _ = select.select([self._fd], [], [], max(wait_s, 0.0))
            return self.port.read(65536) if ready else b""
        data = self.port.read(65536)
        if not data:
            time.sleep(min(max(wait_s, 0.0), 0.002))
        return data

    def write(self, data: bytes) -> None:
        self.port.write(data)

    def set_baud(self, baud: int) -> bool:
        """Switch the host side; False if this port cannot run at ``baud``."""
        try:
            self.port.baudrate = baud
        except (ValueError, serial.SerialException, OSError) as e:
            log.debug("port cannot run at %d baud: %s", baud, e)
            return False
        return True

    def discard_input(self) -> None:
        self.port.reset_input_buffer()

    def close(self) -> None:
        try:
            self.port.close()
        except (serial.SerialException, OSError) as e:
            log.debug("closing port: %s", e)


class SickLmsDriver:
    """LaserDriver for an LMS 200/291: a reader thread owns the port, :meth:`poll` drains.

    Construction opens the port (raising DeviceNotFound, PermissionDeniedOnPort or
    DriverError at once) and starts the thread, which finds the sensor's baud rate, sets
    variant, units and operating baud rate and starts continuous output. While that runs, or
    while recovering, :attr:`fault` says why there are no scans. Scans are stamped with
    ``clock()`` at the arrival of the telegram's last byte minus the telegram's time on the
    wire (≈ the end of the scan).
    """

    def __init__(self, config: SickLmsConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        self._cfg = config
        self._clock = clock
        self._scans: deque[LaserScan] = deque(maxlen=config.queue_size)
        self._reader = TelegramReader({REPLY_ADDRESS_BIT | config.address})
        self._pending: deque[tuple[float, int, Telegram]] = deque()
        self._fault: str | None = "initialising"
        self._fault_type: type[DriverError] = DriverError
        self._streaming = threading.Event()
        self._stop = threading.Event()
        self._closed = False
        self._baud: int | None = None  # rate the sensor was last heard at
        self._link_baud = POWER_ON_BAUD
        self._counts = {"scans": 0, "dropped": 0, "decode": 0, "init": 0}
        self._last_stamp = -math.inf
        self._link: _Link | None = _Link(open_port(config.port))
        self._thread = threading.Thread(target=self._run, name=f"sick-lms {config.port}", daemon=True)
        self._thread.start()

    # ---- LaserDriver -----------------------------------------------------------------------

    @property
    def fault(self) -> str | None:
        """None while scans stream; otherwise what is wrong and what the driver is doing."""
        return self._fault

    def poll(self) -> list[LaserScan]:
        """Scans received since the last poll, oldest first; never blocks."""
        out: list[LaserScan] = []
        while True:
            try:
                out.append(self._scans.popleft())
            except IndexError:
                return out

    def close(self) -> None:
        """Stop continuous output (request mode 0x25), release the port; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        budget = self._cfg.reply_timeout_s * self._cfg.tries + 2.0
        self._thread.join(timeout=budget)
        if self._thread.is_alive():
            log.warning("LMS reader thread on %s did not stop within %.1f s", self._cfg.port, budget)

    def __enter__(self) -> SickLmsDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- extras ----------------------------------------------------------------------------

    @property
    def streaming(self) -> bool:
        """True once continuous output runs (until the next fault)."""
        return self._streaming.is_set()

    @property
    def baud(self) -> int | None:
        """The rate the sensor was last heard at, None before the first answer."""
        return self._baud

    def wait_ready(self, timeout_s: float) -> None:
        """Block until scans stream; after ``timeout_s`` raise the fault as a DriverError."""
        if not self._streaming.wait(timeout_s):
            raise self._fault_type(f"LMS on {self._cfg.port} not streaming: {self._fault}")

    def stats(self) -> DriverStats:
        c = self._counts
        return DriverStats(
            scans=c["scans"],
            dropped_scans=c["dropped"],
            decode_errors=c["decode"],
            crc_errors=self._reader.crc_errors,
            framing_errors=self._reader.framing_errors,
            initialisations=c["init"],
        )

    # ---- reader thread ---------------------------------------------------------------------

    def _run(self) -> None:
        cfg = self._cfg
        try:
            while not self._stop.is_set():
                try:
                    if self._link is None:
                        self._reopen()
                    self._initialise()
                    self._stream()
                except _SensorRestarted as e:
                    self._set_fault(str(e))
                except (serial.SerialException, OSError) as e:
                    self._set_fault(f"link to {cfg.port} lost ({e}); reconnecting")
                    self._drop_link()
                    self._sleep(cfg.retry_delay_s)
                except DriverError as e:
                    kind = DriverError if isinstance(e, _NoAnswer) else type(e)
                    self._set_fault(f"{e}; retrying in {cfg.retry_delay_s:.1f} s", kind)
                    self._sleep(cfg.retry_delay_s)
        except _Stopped:
            pass
        except Exception:
            log.exception("LMS reader thread on %s failed", cfg.port)
            self._set_fault("driver thread crashed (see log)", DriverError)
        finally:
            self._shutdown()

    def _reopen(self) -> None:
        self._link = _Link(open_port(self._cfg.port))
        self._link_baud = POWER_ON_BAUD
        log.info("reopened %s", self._cfg.port)

    def _set_fault(self, message: str | None, kind: type[DriverError] = DriverError) -> None:
        if message is not None:
            self._streaming.clear()
            if message != self._fault:
                log.warning("LMS %s: %s", self._cfg.port, message)
        self._fault = message
        self._fault_type = kind

    def _sleep(self, seconds: float) -> None:
        if self._stop.wait(seconds):
            raise _Stopped

    def _drop_link(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None
        self._pending.clear()
        self._reader.reset()

    def _shutdown(self) -> None:
        """Best effort on the way out: stop continuous output, then close the port."""
        link = self._link
        self._streaming.clear()
        self._fault = "closed"
        if link is None:
            return
        try:
            if self._baud is not None:
                self._stop_stream(link)
        except (serial.SerialException, OSError) as e:
            log.warning("could not stop LMS output on %s: %s", self._cfg.port, e)
        finally:
            self._drop_link()

    def _stop_stream(self, link: _Link) -> None:
        request = build_telegram(Command.MODE, bytes((Mode.REQUEST,)), self._cfg.address)
        for _ in range(self._cfg.tries):
            link.write(request)
            deadline = time.monotonic() + self._cfg.reply_timeout_s
            while time.monotonic() < deadline:
                for tel in self._reader.feed(link.read(0.02)):
                    if tel.command == Reply.MODE and tel.address is not None:
                        log.info("LMS on %s left continuous output", self._cfg.port)
                        return
        log.warning("LMS on %s did not confirm leaving continuous output", self._cfg.port)

    # ---- telegram exchange -----------------------------------------------------------------

    def _next(self, deadline: float) -> tuple[float, int, Telegram] | None:
        """The next received unit with the time its last byte arrived and its size on the
        wire, or None at ``deadline``.

        One read can hold several telegrams (the reader thread was late): the last byte read
        arrived at about the read's time, and each unit ended the line time of the bytes
        after it earlier, so telegrams batched in one read keep distinct, increasing times.
        """
        assert self._link is not None
        while not self._pending:
            if self._stop.is_set():
                raise _Stopped
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            data = self._link.read(min(remaining, 0.05))
            if data:
                t = self._clock()
                units = self._reader.feed(data)
                after = self._reader.buffered
                stamped: list[tuple[float, int, Telegram]] = []
                for tel in reversed(units):
                    size = _wire_size(tel)
                    stamped.append((t - wire_time_s(after, self._link_baud), size, tel))
                    after += size
                self._pending.extend(reversed(stamped))
        return self._pending.popleft()

    def _transact(
        self, command: int, data: bytes, reply: int, timeout_s: float, tries: int | None = None
    ) -> Telegram:
        """Send a telegram and return the reply with code ``reply``; resend on NAK/timeout.

        Raises _NoAnswer when nothing came, ProtocolError when every try was refused,
        _SensorRestarted on a power-up telegram.
        """
        assert self._link is not None
        raw = build_telegram(command, data, self._cfg.address)
        tries = self._cfg.tries if tries is None else tries
        refused = 0
        for _ in range(tries):
            self._link.write(raw)
            deadline = time.monotonic() + timeout_s
            while (item := self._next(deadline)) is not None:
                tel = item[2]
                if tel.command == Reply.POWER_UP and tel.address is not None:
                    self._baud = self._link_baud
                    raise _SensorRestarted("LMS power-cycled (power-up telegram); re-initialising")
                if tel.is_nak or tel.command == Reply.NOT_ACKNOWLEDGED:
                    refused += 1
                    log.debug("LMS refused %s", raw.hex())
                    break
                if tel.command == reply and tel.address is not None:
                    return tel
        what = f"telegram 0x{command:02X} {data.hex()}"
        if refused == tries:
            raise ProtocolError(f"LMS refused {what} {tries} times (NAK / 0x92)")
        raise _NoAnswer(
            f"no 0x{reply:02X} reply to {what} after {tries} tries "
            f"at {self._link_baud} baud on {self._cfg.port}"
        )

    def _mode(self, mode: int, extra: bytes = b"", what: str = "") -> None:
        tel = self._transact(Command.MODE, bytes((mode,)) + extra, Reply.MODE, self._cfg.mode_timeout_s)
        result = tel.data[0] if tel.data else -1
        if result != 0:
            reason = {1: "not possible (wrong password?)", 2: "LMI fault"}.get(result, "unknown")
            raise ProtocolError(f"LMS refused {what or f'mode 0x{mode:02X}'}: {reason}")

    def _settle(self) -> None:
        """Pause after a baud change and forget what arrived during it."""
        assert self._link is not None
        self._sleep(self._cfg.settle_s)
        self._link.discard_input()
        self._reader.reset()
        self._pending.clear()

    # ---- initialisation --------------------------------------------------------------------

    def _initialise(self) -> None:
        self._counts["init"] += 1
        cfg = self._cfg
        self._streaming.clear()  # the last fault (or "initialising") stays until streaming
        found = self._find_baud()
        self._mode(Mode.REQUEST, what="request mode")
        status = decode_status(self._transact(Command.STATUS, b"", Reply.STATUS, cfg.reply_timeout_s))
        log.info("LMS on %s answers at %d baud: %s", cfg.port, found, status)
        if found != cfg.baud:
            self._switch_baud(cfg.baud)
        variant = cfg.variant
        tel = self._transact(Command.VARIANT, variant.encode(), Reply.VARIANT, cfg.mode_timeout_s)
        if tel.data[:1] != b"\x01" or tel.data[1:5] != variant.encode():
            raise ProtocolError(f"LMS rejected variant {variant.fov_deg}°/{variant.resolution_cdeg / 100}°")
        self._mode(Mode.INSTALLATION, cfg.password, "installation mode")
        block = self._transact(Command.READ_CONFIG, b"", Reply.CONFIG, cfg.config_timeout_s).data
        wanted = patch_config_block(block, cfg.measuring_mode, cfg.units)
        if wanted != block:
            tel = self._transact(Command.WRITE_CONFIG, wanted, Reply.CONFIG_WRITTEN, cfg.config_timeout_s)
            if tel.data[:1] != b"\x01":
                raise ProtocolError("LMS refused the configuration (units / measuring mode)")
        self._mode(Mode.CONTINUOUS, what="continuous output")

    def _find_baud(self) -> int:
        """Probe the candidate rates; return the one the sensor answers at.

        Each probe asks the sensor to switch to the rate being probed: a no-op for a sensor
        already there, line noise at any other rate, and it tells an emulator behind a TCP
        link (where the host cannot change the wire speed) which rate the host is using.
        """
        assert self._link is not None
        order = baud_candidates((self._baud, self._cfg.baud))
        for baud in order:
            if not self._link.set_baud(baud):
                continue
            self._link_baud = baud
            self._link.discard_input()
            self._reader.reset()
            self._pending.clear()
            try:
                self._transact(
                    Command.MODE,
                    bytes((BAUD_MODES[baud],)),
                    Reply.MODE,
                    self._cfg.reply_timeout_s,
                    self._cfg.probe_tries,
                )
            except (_NoAnswer, ProtocolError):
                continue
            self._baud = baud
            self._settle()
            return baud
        rates = ", ".join(str(b) for b in order)
        raise _NoAnswer(
            f"no answer from the LMS on {self._cfg.port} at {rates} baud: "
            "check power, cable (RS-232 or RS-422) and port"
        )

    def _switch_baud(self, baud: int) -> None:
        assert self._link is not None
        current = self._link_baud
        if not self._link.set_baud(baud):
            raise DriverError(f"{self._cfg.port} cannot run at {baud} baud")
        self._link.set_baud(current)
        self._mode(BAUD_MODES[baud], what=f"{baud} baud")
        self._link.set_baud(baud)
        self._link_baud = baud
        self._baud = baud
        self._settle()
        try:
            self._transact(Command.STATUS, b"", Reply.STATUS, self._cfg.reply_timeout_s)
        except _NoAnswer as e:
            raise _NoAnswer(
                f"LMS switched to {baud} baud but does not answer at it "
                "(500 kbaud needs RS-422 and a UART that supports it)"
            ) from e
        log.info("LMS on %s now at %d baud", self._cfg.port, baud)

    # ---- streaming -------------------------------------------------------------------------

    def _stream(self) -> None:
        cfg = self._cfg
        self._set_fault(None)
        self._streaming.set()
        log.info("LMS on %s streaming at %d baud", cfg.port, self._link_baud)
        deadline = time.monotonic() + cfg.scan_timeout_s
        while True:
            item = self._next(deadline)
            if item is None:
                raise _NoAnswer(f"no scan from the LMS on {cfg.port} for {cfg.scan_timeout_s:.1f} s")
            t_rx, size, tel = item
            if tel.command == Reply.VALUES and tel.address is not None:
                try:
                    scan = decode_measurements(tel, cfg.measuring_mode, cfg.variant)
                except ProtocolError as e:
                    self._counts["decode"] += 1
                    log.warning("dropping bad scan: %s", e)
                    continue
                # each scan ends after the previous one: keep stamps strictly increasing even
                # when an emulator's burst beats the line-rate estimate of _next
                stamp = max(t_rx - wire_time_s(size, self._link_baud), self._last_stamp + 1e-6)
                self._last_stamp = stamp
                self._push(self._laser_scan(scan, stamp))
                deadline = time.monotonic() + cfg.scan_timeout_s
            elif tel.command == Reply.POWER_UP and tel.address is not None:
                self._baud = self._link_baud
                raise _SensorRestarted("LMS power-cycled (power-up telegram); re-initialising")

    def _push(self, scan: LaserScan) -> None:
        if len(self._scans) == self._scans.maxlen:
            self._counts["dropped"] += 1
        self._scans.append(scan)
        self._counts["scans"] += 1

    def _laser_scan(self, scan: Scan, stamp_s: float) -> LaserScan:
        """SI scan for the agent: NO_RETURN beams carry max range, flags per beam."""
        max_range = scan.max_range_m
        ranges = np.where(scan.no_return, max_range, scan.ranges_m)
        flags = np.where(scan.no_return, BeamFlag.NO_RETURN.value, BeamFlag.OK.value)
        flags = np.where(scan.dazzle, BeamFlag.DAZZLE.value, flags).astype(np.uint8)
        ranges.flags.writeable = False
        flags.flags.writeable = False
        return LaserScan(
            stamp_s=stamp_s,
            angle_min_rad=scan.angle_min_rad,
            angle_increment_rad=scan.angle_increment_rad,
            ranges_m=ranges,
            max_range_m=max_range,
            flags=flags,
            mount=self._cfg.mount,
        )


def baud_candidates(preferred: Iterable[int | None]) -> list[int]:
    """Probe order: ``preferred`` rates first, then every LMS rate, without repeats."""
    return list(dict.fromkeys(b for b in (*preferred, *BAUD_MODES) if b is not None))


def _wire_size(tel: Telegram) -> int:
    """Bytes ``tel`` occupied on the line."""
    if tel.address is None:
        return 1
    return len(tel.data) + (7 if tel.status is None else 8)
