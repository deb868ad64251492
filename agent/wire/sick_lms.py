"""SICK LMS 200/291 laser scanner: command and reply codes, modes, units, variants, and decoding.

Pure (no I/O). The driver (``agent.drivers.sick_lms``) decodes the sensor's replies with
these: 0xB0 measured values into ranges, bearings and per-value flags, 0xB1 status, the
configuration block it patches. Framing is in :mod:`agent.wire.sick_telegram`; the sensor
side (what ``sim_agent.emulators.sick_lms`` encodes) in ``sim_agent.emulators.sick_lms_sensor_side``.
Code values and data offsets follow sicktoolbox, ARIA and Player
(``shared/protocols/sick_lms2xx.md``).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from types import MappingProxyType
from typing import Final

import numpy as np
from numpy.typing import NDArray

from agent.wire.errors import WireError
from agent.wire.sick_telegram import Telegram


class SickDecodeError(WireError):
    """A telegram's content breaks the LMS protocol (wrong reply, value count or length)."""


# --------------------------------------------------------------------------------------------
# Protocol constants
# --------------------------------------------------------------------------------------------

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
        """The variant whose complete scan has ``values`` values; SickDecodeError if none."""
        for fov, res in _VARIANTS:
            if fov * 100 // res + 1 == values:
                return Variant(fov, res)
        raise SickDecodeError(f"no LMS variant sends {values} values per scan")


_VARIANTS: Final = frozenset({(180, 100), (180, 50), (100, 100), (100, 50), (100, 25)})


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
        return self.angle_min_rad + self.angle_increment_rad * np.arange(len(self.values), dtype=np.float64)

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
    length. Raises SickDecodeError on a malformed telegram.
    """
    if telegram.command != Reply.VALUES:
        raise SickDecodeError(f"expected a 0xB0 telegram, got 0x{telegram.command:02X}")
    mode = RANGE_MODES.get(measuring_mode)
    if mode is None:
        raise SickDecodeError(f"measuring mode 0x{measuring_mode:02X} has no range values")
    data = telegram.data
    if len(data) < 2:
        raise SickDecodeError("0xB0 telegram without a count word")
    count = data[0] | (data[1] << 8)
    n = count & 0x3FF
    unit_code = count >> 14
    if unit_code == 3:
        raise SickDecodeError(f"0xB0 count word 0x{count:04X} has undefined units")
    extra = len(data) - 2 - 2 * n
    if extra not in (0, 1):
        raise SickDecodeError(f"0xB0 telegram announces {n} values but carries {len(data) - 2} bytes")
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
        ranges_m=(values * units.metres).astype(np.float64),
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
            raise SickDecodeError(f"scan has {n} values, variant {variant} sends {expected}")
        if not partial:
            return variant.angle_min_rad, variant.increment_rad
    elif not partial:
        try:
            v = Variant.from_count(n)
        except SickDecodeError:
            pass
        else:
            return v.angle_min_rad, v.increment_rad
    one = math.radians(1.0)
    return -one * (n - 1) / 2.0 + math.radians(offset_cdeg / 100.0), one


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


def decode_status(telegram: Telegram) -> LmsStatus:
    """Decode an 0xB1 reply; SickDecodeError if it is too short."""
    d = telegram.data
    if telegram.command != Reply.STATUS or len(d) < 122:
        raise SickDecodeError(f"malformed status reply 0x{telegram.command:02X} of {len(d)} bytes")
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


def patch_config_block(block: bytes, measuring_mode: int, units: Units) -> bytes:
    """``block`` with measuring mode (byte 5) and units (byte 6) replaced."""
    if len(block) < 7:
        raise SickDecodeError(f"configuration block of {len(block)} bytes is too short")
    out = bytearray(block)
    out[5] = measuring_mode
    out[6] = int(units)
    return bytes(out)


def wire_time_s(n_bytes: int, baud: int) -> float:
    """Seconds ``n_bytes`` take on an 8N1 line (10 bits per byte)."""
    return n_bytes * 10.0 / baud
